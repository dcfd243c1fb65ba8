"""The policy's normalisation bounds: checked before use (NaN until the training set's statistics are set)."""

from __future__ import annotations

import torch

from tvfdit.normalize import MissingStatisticError


def finite(low: torch.Tensor, high: torch.Tensor) -> bool:
    return bool(torch.isfinite(low).all() and torch.isfinite(high).all())


def checked_bounds(low: torch.Tensor, high: torch.Tensor, missing: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` in fp32, or :class:`MissingStatisticError` with ``missing`` while they are NaN.

    The check reads tensor values, so it runs eagerly only (a compiled training step would break its
    graph on it every step; the trainer sets the statistics before it compiles).
    """
    if not torch.compiler.is_compiling() and not finite(low, high):
        raise MissingStatisticError(missing)
    return low.float(), high.float()
