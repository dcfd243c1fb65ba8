"""Conditional flow matching as plain functions (the pi0 / openpi convention).

tau = 1 is pure noise, tau = 0 is data:

    x_tau = tau * eps + (1 - tau) * A        u = d x_tau / d tau = eps - A

Training regresses ``v_theta(x_tau, o)`` onto ``u``; sampling integrates ``dx/dtau = v`` from tau = 1 to
tau = 0 with Euler steps ``x <- x + dt * v``, ``dt = -1 / num_steps``.

Guided continuation (real-time chunking, Black et al. 2025, "Real-Time Execution of Action Chunking
Flow Policies"): the next chunk is inpainted against the previous chunk's remaining actions ``Y``. In
our time convention the predicted clean chunk of a step is ``A_hat = x - tau * v`` and the guided
velocity is

    v' = v - w(tau) * (d A_hat / d x)^T [W * (Y - A_hat)]     (one vector-Jacobian product)

with ``W`` the soft mask of :func:`prefix_weights` over the chunk's rows and the guidance weight
``w(tau) = min(max_guidance, (1 - s) / (s * r2))``, ``r2 = (1 - s)^2 / (s^2 + (1 - s)^2)``, where
``s = 1 - tau`` is the paper's time (0 noise, 1 data). The sign is the paper's: its velocity is
``A - eps = -v`` here, so its ``v + w * g`` becomes ``v - w * g``; an Euler step with ``dt < 0`` then
moves ``x`` along ``g``, which lowers the weighted error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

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


# ---------------------------------------------------------------------- guided continuation (RTC)


def prefix_weights(chunk_size: int, delay: int, overlap: int) -> torch.Tensor:
    """The soft mask W (H,) float32 of the previous chunk's remaining actions (the paper's eq. 5).

    Rows ``i < d`` (executed while the new chunk is computed) get 1; the rest of the overlap,
    ``d <= i < overlap``, decays as ``c_i * (exp(c_i) - 1) / (e - 1)`` with
    ``c_i = (overlap - i) / (overlap - d + 1)``; rows from ``overlap`` on (the previous chunk has no
    action for them) get 0. ``d`` beyond the overlap freezes the whole overlap.
    """
    if chunk_size < 1 or delay < 0 or not 0 <= overlap <= chunk_size:
        raise ValueError(
            f"prefix_weights needs chunk_size >= 1, delay >= 0 and 0 <= overlap <= chunk_size, got "
            f"chunk_size={chunk_size}, delay={delay}, overlap={overlap}"
        )
    d = min(delay, overlap)
    w = torch.zeros(chunk_size, dtype=torch.float64)
    w[:d] = 1.0
    i = torch.arange(d, overlap, dtype=torch.float64)
    c = (overlap - i) / (overlap - d + 1)
    w[d:overlap] = c * torch.expm1(c) / (math.e - 1.0)
    return w.float()


def guidance_weight(tau: float, max_guidance: float) -> float:
    """``min(max_guidance, (1 - s) / (s * r2))`` at our flow time ``tau`` (``s = 1 - tau``; infinite,
    so clipped, at the pure-noise end). 0 when ``max_guidance`` is 0."""
    if max_guidance <= 0.0:
        return 0.0
    s = 1.0 - tau
    if s <= 0.0 or s >= 1.0:
        return float(max_guidance)
    inv_r2 = (s * s + (1.0 - s) ** 2) / (1.0 - s) ** 2
    return float(min(max_guidance, (1.0 - s) / s * inv_r2))


def guided_velocity(
    velocity: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
    x: torch.Tensor,
    tau: torch.Tensor,
    step: int,
    target: torch.Tensor,
    weights: torch.Tensor,
    weight: float,
) -> torch.Tensor:
    """The guided velocity ``v - weight * (dA_hat/dx)^T [W * (target - A_hat)]`` (B, H, A).

    ``x``/``target`` (B, H, A) (``target``: the previous chunk's remaining actions in the normalised
    space, any values where ``weights`` is 0), ``weights`` (H,), ``tau`` (B,). ``velocity`` must be
    differentiable in ``x``; it runs once with autograd and its graph is walked back once (a
    vector-Jacobian product: about three forward passes of the expert).
    """
    if torch.is_inference_mode_enabled():
        raise RuntimeError(
            "guided sampling needs autograd through the expert: call it under torch.no_grad(), not "
            "torch.inference_mode()"
        )
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        v = velocity(x, tau, step).to(x.dtype)
        clean = x - tau.to(x.dtype)[:, None, None] * v  # A_hat (B, H, A)
        err = weights.to(x)[None, :, None] * (target.to(x) - clean)  # (B, H, A)
        (g,) = torch.autograd.grad(clean, x, grad_outputs=err.detach())
    return (v - weight * g).detach()


def guided_euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int,
    target: torch.Tensor,
    weights: torch.Tensor,
    max_guidance: float,
) -> torch.Tensor:
    """:func:`euler_sample` with every step's velocity guided towards ``target`` (B, H, A) under the
    mask ``weights`` (H,) (see :func:`guided_velocity`).

    A step whose guidance weight is 0 (``max_guidance`` 0, or an all-zero mask) runs exactly the plain
    step, without autograd: with ``max_guidance=0`` the result equals :func:`euler_sample` bit for bit.
    """
    dt = -1.0 / num_steps
    x = noise
    b = noise.shape[0]
    guide = bool(weights.any())
    for i in range(num_steps):
        tau = torch.full((b,), 1.0 + i * dt, device=noise.device, dtype=torch.float32)
        w = guidance_weight(1.0 + i * dt, max_guidance) if guide else 0.0
        if w == 0.0:
            x = x + dt * velocity(x, tau, i).to(x.dtype)
        else:
            x = x + dt * guided_velocity(velocity, x, tau, i, target, weights, w)
    return x


@dataclass(frozen=True)
class ChunkPrefix:
    """What a guided chunk continues: the previous chunk's remaining ``actions`` (B, R, A) in robot
    units, from the new chunk's first tick on, and the ``delay`` d in ticks until the new chunk
    arrives (its first d rows are frozen). ``max_guidance``: the clip of the guidance weight (the
    paper's 5)."""

    actions: torch.Tensor
    delay: int
    max_guidance: float = 5.0

    def __post_init__(self) -> None:
        if self.actions.dim() != 3 or self.actions.shape[1] < 1:
            raise ValueError(
                f"ChunkPrefix.actions has shape {tuple(self.actions.shape)}; give (B, R, A) with R >= 1"
            )
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"ChunkPrefix.delay={self.delay!r} must be an int >= 0 (ticks)")
        if not (math.isfinite(self.max_guidance) and self.max_guidance >= 0):
            raise ValueError(f"ChunkPrefix.max_guidance={self.max_guidance!r} must be a finite number >= 0")

    def target_and_weights(
        self, chunk_size: int, normalize: Callable[[torch.Tensor], torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(target (B, H, A), weights (H,))``: the remaining actions through ``normalize`` (robot
        units -> the flow's space), zero-padded (or cut) to ``chunk_size`` rows, and their mask."""
        y = normalize(self.actions[:, :chunk_size].float())  # (B, R, A)
        b, r, n = y.shape
        target = torch.zeros(b, chunk_size, n, dtype=torch.float32, device=y.device)
        target[:, :r] = y
        return target, prefix_weights(chunk_size, self.delay, r).to(y.device)
