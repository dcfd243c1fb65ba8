"""RMSNorm and GatedRMS.

GatedRMS (the paper cites it without a formula): ``y = w * RMSNorm(x) * sigmoid(x @ W_g + b_g)``. The
sigmoid gate is bounded in (0, 1), so it can damp outlier features, never amplify them.
"""

from __future__ import annotations

import torch
from torch import nn


class RMSNorm(nn.Module):
    """``w * x / rms(x)`` over the last dimension (computed in fp32)."""

    def __init__(self, dim: int, eps: float = 1e-6, affine: bool = True) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim)) if affine else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        if self.weight is not None:
            y = y * self.weight.float()
        return y.to(x.dtype)


class GatedRMSNorm(nn.Module):
    """``w * RMSNorm(x) * sigmoid(x @ W_g + b_g)``. The gate starts open-ish (bias 0 -> 0.5)."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.norm = RMSNorm(dim, eps)
        self.gate = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x) * torch.sigmoid(self.gate(x))
