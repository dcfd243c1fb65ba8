"""The validation loss: the flow-matching loss over a fixed subset with a fixed noise generator, so
that its values are comparable over a run."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

from tvfdit.train.batches import to_device

VAL_NOISE_SEED = 12_345


@torch.no_grad()
def validation_loss(
    policy: Any,
    dataset: Any,
    indices: Sequence[int],
    batch_size: int,
    device: torch.device,
    autocast: Callable[[], Any],
) -> float:
    """Mean loss of ``policy`` over ``dataset[indices]`` (in eval mode, back to train mode after)."""
    subset = torch.utils.data.Subset(dataset, indices)
    loader = torch.utils.data.DataLoader(subset, batch_size=batch_size, shuffle=False)
    gen = torch.Generator().manual_seed(VAL_NOISE_SEED)
    policy.eval()
    total, count = 0.0, 0
    for batch in loader:
        with autocast():
            loss, _ = policy.compute_loss(to_device(batch, device), gen)
        n = len(batch["actions"])
        total, count = total + float(loss) * n, count + n
    policy.train()
    return total / max(count, 1)
