"""Activations. "Leaky GELU" (the paper's, no standard definition): ``GELU(x) + a * x``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LeakyGELU(nn.Module):
    """``f(x) = GELU(x) + slope * x``: GELU with a small linear leak for negative inputs."""

    def __init__(self, slope: float = 0.01) -> None:
        super().__init__()
        self.slope = slope

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(x) + self.slope * x

    def extra_repr(self) -> str:
        return f"slope={self.slope}"


def make_activation(name: str, leaky_slope: float = 0.01) -> nn.Module:
    """``leaky_gelu`` | ``gelu`` | ``silu``."""
    if name == "leaky_gelu":
        return LeakyGELU(leaky_slope)
    if name == "gelu":
        return nn.GELU()
    if name == "silu":
        return nn.SiLU()
    raise ValueError(f"unknown activation {name!r}; use 'leaky_gelu', 'gelu' or 'silu'")
