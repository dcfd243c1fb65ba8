"""Success and smoothness statistics as plain functions."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (better than the normal one at small n or p near 0/1)."""
    if n <= 0:
        raise ValueError("wilson_interval needs at least one trial")
    if not 0 <= successes <= n:
        raise ValueError(f"successes={successes} must lie in [0, n={n}]")
    z = _z(confidence)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def _z(confidence: float) -> float:
    """Two-sided normal quantile, by bisection on erf (no scipy needed)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence} must lie in (0, 1)")
    target = confidence
    lo, hi = 0.0, 10.0
    for _ in range(100):
        mid = (lo + hi) / 2
        if math.erf(mid / math.sqrt(2)) < target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def stage_distribution(max_stages: Sequence[int], n_stages: int = 4) -> dict[int, int]:
    """How many episodes reached each top reward stage 0..n_stages."""
    counts = {s: 0 for s in range(n_stages + 1)}
    for s in max_stages:
        if not 0 <= int(s) <= n_stages:
            raise ValueError(f"reward stage {s} outside 0..{n_stages}")
        counts[int(s)] += 1
    return counts


def seam_jump(commands: np.ndarray, stamps: np.ndarray) -> float:
    """The largest change of one commanded joint at a chunk switch: over the ticks k whose newest
    chunk ``stamps[k]`` differs from tick k-1's (both from a chunk, ``-1`` marks a hold),
    ``max_j |commands[k, j] - commands[k-1, j]|``. ``commands`` (T, A), ``stamps`` (T,); 0 when no
    chunk switched."""
    if len(commands) != len(stamps):
        raise ValueError(f"seam_jump: {len(commands)} commands but {len(stamps)} stamps")
    if len(commands) < 2:
        return 0.0
    switch = (stamps[1:] != stamps[:-1]) & (stamps[1:] >= 0) & (stamps[:-1] >= 0)  # (T-1,)
    if not switch.any():
        return 0.0
    jumps = np.abs(np.diff(np.asarray(commands, dtype=np.float64), axis=0))  # (T-1, A)
    return float(jumps[switch].max())


def mean_jerk(commands: np.ndarray) -> float:
    """Mean absolute third difference of the commanded joints (T, A), per tick^3 (0 under 4 ticks)."""
    if len(commands) < 4:
        return 0.0
    return float(np.abs(np.diff(np.asarray(commands, dtype=np.float64), n=3, axis=0)).mean())
