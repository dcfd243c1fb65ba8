"""Read-out tokens: per camera, K condition tokens read out of the current frame by a position-specific
linear map (:class:`~tvfdit.config.ReadoutConfig`; not in the paper, see the ``tiny-demo`` preset).

Each of the frame's P projected patch tokens (the adapter's :meth:`~tvfdit.models.adapter.Adapter.project`)
is reduced to ``rank`` channels, then one Linear per camera maps all P * rank values to K * D: it knows
where each patch is, so it can read where an object lies. The tokens are appended after the adapter's.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tvfdit.config import ReadoutConfig


class Readout(nn.Module):
    def __init__(self, cfg: ReadoutConfig, width: int, n_cameras: int, num_patches: int) -> None:
        super().__init__()
        if num_patches < 1:
            raise ValueError("the read-out tokens need the encoder's patch count (num_patches)")
        self.cfg = cfg
        self.num_patches = num_patches
        self.reduce = nn.Linear(width, cfg.rank)
        self.per_camera = nn.ModuleList(
            nn.Linear(num_patches * cfg.rank, cfg.tokens * width) for _ in range(n_cameras)
        )
        for lin in (self.reduce, *self.per_camera):
            nn.init.normal_(lin.weight, std=0.02)
            nn.init.zeros_(lin.bias)

    def forward(self, projected: torch.Tensor, cameras: Sequence[int]) -> torch.Tensor:
        """``projected`` (N, P, D) adapter-projected tokens of N frames, ``cameras`` their camera
        indices -> read-out tokens (N, K, D)."""
        n, p, d = projected.shape
        if p != self.num_patches:
            raise ValueError(f"the read-out is for {self.num_patches} patches per frame, got {p}")
        r = self.reduce(projected).reshape(n, -1)  # (N, P*rank)
        groups: dict[int, list[int]] = {}
        for i, c in enumerate(cameras):
            groups.setdefault(c, []).append(i)
        parts = [self.per_camera[c](r[idx]) for c, idx in groups.items()]  # one Linear call per camera
        order = torch.tensor([i for idx in groups.values() for i in idx], device=r.device)
        return torch.cat(parts)[order.argsort()].view(n, -1, d)

    def current(self, projected: torch.Tensor) -> torch.Tensor:
        """``projected`` (B, T, C, P, D) of an observation -> the current (last) frames' read-out tokens
        (B, C*K, D), camera-major."""
        b, _, c, p, d = projected.shape
        current = projected[:, -1].reshape(b * c, p, d)
        return self(current, list(range(c)) * b).reshape(b, -1, d)
