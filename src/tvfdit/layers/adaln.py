"""AdaLN helpers (DiT): ``modulate`` and the sinusoidal time embedding."""

from __future__ import annotations

import math

import torch


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``x * (1 + scale) + shift``; ``x`` (B, H, D), ``shift``/``scale`` (B, D)."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def timestep_embedding(
    t: torch.Tensor, dim: int, max_period: float = 10000.0, scale: float = 1000.0
) -> torch.Tensor:
    """Sinusoidal embedding of flow times ``t`` (B,) in [0, 1] -> (B, dim).

    ``t`` is multiplied by ``scale`` first so that the frequencies resolve the unit interval (as DiT does
    with integer diffusion steps).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = (t.float() * scale)[:, None] * freqs[None]  # (B, dim/2)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
