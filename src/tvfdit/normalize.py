"""Action normalisation: soft min-max (default) and quantile, as plain functions.

Soft min-max maps ``[lo - m, hi + m]`` to ``[-1, 1]`` per dimension with ``m = margin * (hi - lo) + 1e-6``
(so a constant dimension does not divide by zero). No clipping; the inverse is exact. ``quantile``
uses q01/q99 in place of min/max. A missing statistic is an error, never a pass-through.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

STAT_KEYS = {"soft_minmax": ("min", "max"), "quantile": ("q01", "q99")}


class MissingStatisticError(KeyError):
    """A normalisation statistic the policy needs is not there."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def bounds_from_stats(
    stats: Mapping[str, np.ndarray | torch.Tensor | list], mode: str = "soft_minmax", margin: float = 0.01
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of the interval mapped to [-1, 1], from dataset statistics of one feature."""
    if mode not in STAT_KEYS:
        raise ValueError(f"unknown normalization mode {mode!r}; use one of {list(STAT_KEYS)}")
    lo_key, hi_key = STAT_KEYS[mode]
    missing = [k for k in (lo_key, hi_key) if k not in stats]
    if missing:
        raise MissingStatisticError(
            f"normalization mode {mode!r} needs statistics {lo_key!r} and {hi_key!r}, but {missing} "
            f"are missing (have {sorted(stats)}); recompute the dataset statistics or pick another mode"
        )
    lo = torch.as_tensor(np.asarray(stats[lo_key], dtype=np.float64))
    hi = torch.as_tensor(np.asarray(stats[hi_key], dtype=np.float64))
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError(
            f"statistics {lo_key!r}/{hi_key!r} must be 1-D of equal length, got {lo.shape}, {hi.shape}"
        )
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ValueError(f"statistics {lo_key!r}/{hi_key!r} contain NaN or inf")
    if (hi < lo).any():
        bad = torch.nonzero(hi < lo).flatten().tolist()
        raise ValueError(f"statistic {hi_key!r} < {lo_key!r} in dimensions {bad}")
    m = margin * (hi - lo) + 1e-6
    return (lo - m).float(), (hi + m).float()


def normalize(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Robot units -> [-1, 1] (no clipping). ``x`` (..., A); ``low``/``high`` (A,)."""
    return 2.0 * (x - low) / (high - low) - 1.0


def unnormalize(y: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Exact inverse of :func:`normalize`."""
    return (y + 1.0) * 0.5 * (high - low) + low
