"""A torch policy that honours the policy contract, for the adapter and server tests."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import torch

from tvfdit.runtime.spec import PolicySpec


class FakeTorchPolicy(torch.nn.Module):
    """``sample_actions`` = image mean (so corrupted images change the answer) + seeded noise."""

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.config = SimpleNamespace(**spec.to_dict())
        self.config.cameras, self.config.image_size = tuple(spec.cameras), tuple(spec.image_size)
        self.scale = torch.nn.Parameter(torch.tensor(0.01))
        self.seen: list[dict[str, Any]] = []

    def action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The "training data's" action range: wide enough for what ``sample_actions`` returns."""
        a = self.config.action_dim
        return torch.full((a,), -10.0), torch.full((a,), 10.0)

    def sample_actions(
        self, observation: dict[str, Any], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        c = self.config
        b = len(observation["prompt"])
        for cam in c.cameras:
            img = observation["images"][cam]
            assert img.dtype == torch.uint8 and img.shape == (b, c.n_frames, 3, *c.image_size), img.shape
        self.seen.append(observation)
        means = torch.stack(
            [observation["images"][cam].float().mean(dim=(1, 2, 3, 4)) for cam in c.cameras], -1
        )
        noise = torch.randn(b, c.chunk_size, c.action_dim, generator=generator)
        out = self.scale * means.mean(-1)[:, None, None] + 0.1 * noise  # (B, H, A)
        if c.state_dim > 0:
            out = out + observation["state"].sum(-1)[:, None, None]
        return out
