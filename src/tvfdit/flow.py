"""Conditional flow matching as plain functions (the pi0 / openpi convention).

tau = 1 is pure noise, tau = 0 is data:

    x_tau = tau * eps + (1 - tau) * A        u = d x_tau / d tau = eps - A

Training regresses ``v_theta(x_tau, o)`` onto ``u``; sampling integrates ``dx/dtau = v`` from tau = 1 to
tau = 0 with Euler steps ``x <- x + dt * v``, ``dt = -1 / num_steps``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def sample_time(
    batch_size: int,
    *,
    beta_a: float = 1.5,
    beta_b: float = 1.0,
    scale: float = 0.999,
    offset: float = 0.001,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """tau ~ Beta(a, b) * scale + offset, shape (B,), float32.

    Drawn from ``generator`` (``torch.distributions`` cannot take one), so the same generator gives the
    same times.
    """
    u = sample_beta(batch_size, beta_a, beta_b, generator=generator)
    return (u * scale + offset).to(device)


def sample_beta(n: int, a: float, b: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Beta(a, b) samples (n,), float32.

    b == 1 (the paper's Beta(1.5, 1)): exact inverse CDF, ``u ** (1 / a)`` with ``u = torch.rand``.
    Otherwise X / (X + Y), X ~ Gamma(a), Y ~ Gamma(b), by Marsaglia-Tsang rejection.
    """
    if b == 1.0:
        return torch.rand(n, generator=generator) ** (1.0 / a)
    x = _sample_gamma(n, a, generator)
    y = _sample_gamma(n, b, generator)
    return x / (x + y)


def _sample_gamma(n: int, shape: float, generator: torch.Generator | None) -> torch.Tensor:
    """Gamma(shape, 1) samples (n,) in float64 by Marsaglia-Tsang rejection (shape < 1 by boosting)."""
    boost = shape < 1.0
    k = shape + 1.0 if boost else shape
    d = k - 1.0 / 3.0
    c = 1.0 / (9.0 * d) ** 0.5
    out = torch.empty(n, dtype=torch.float64)
    filled = 0
    while filled < n:
        m = 2 * (n - filled) + 8
        z = torch.randn(m, dtype=torch.float64, generator=generator)
        u = torch.rand(m, dtype=torch.float64, generator=generator)
        v = (1.0 + c * z) ** 3
        ok = (v > 0) & (
            torch.log(u.clamp_min(1e-300)) < 0.5 * z**2 + d - d * v + d * torch.log(v.clamp_min(1e-300))
        )
        acc = (d * v)[ok][: n - filled]
        out[filled : filled + acc.numel()] = acc
        filled += acc.numel()
    if boost:
        u = torch.rand(n, dtype=torch.float64, generator=generator)
        out = out * u ** (1.0 / shape)
    return out.float()


def interpolate(actions: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """``x_tau = tau * eps + (1 - tau) * A``; ``actions``/``noise`` (B, H, A), ``tau`` (B,)."""
    t = tau.to(actions.dtype)[:, None, None]
    return t * noise + (1.0 - t) * actions


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """``u = eps - A`` (the time derivative of the interpolation)."""
    return noise - actions


def masked_mse(pred: torch.Tensor, target: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over valid steps, in fp32.

    ``pred``/``target`` (B, H, A); ``pad`` (B, H) True where the step is padding (excluded). Averaged
    over the action dimensions and the valid steps of the whole batch.
    """
    err = (pred.float() - target.float()).pow(2).mean(-1)  # (B, H)
    if pad is None:
        return err.mean()
    valid = (~pad).float()
    return (err * valid).sum() / valid.sum().clamp_min(1.0)


def euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int = 10,
) -> torch.Tensor:
    """Integrate ``dx/dtau = velocity(x, tau, step)`` from tau = 1 (``noise``) to tau = 0 in
    ``num_steps`` steps.

    ``velocity(x (B, H, A), tau (B,), step) -> (B, H, A)``, ``step`` = 0 .. num_steps - 1 the index of
    the step (at tau = 1 - step / num_steps), for a velocity that precomputed per-step inputs.
    """
    dt = -1.0 / num_steps
    x = noise
    b = noise.shape[0]
    for i in range(num_steps):
        tau = torch.full((b,), 1.0 + i * dt, device=noise.device, dtype=torch.float32)
        x = x + dt * velocity(x, tau, i).to(x.dtype)
    return x
