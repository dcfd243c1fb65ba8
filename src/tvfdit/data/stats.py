"""Dataset statistics: streaming accumulators and the policy's normalisation statistics.

Low-dimensional features (actions, state; ``(N, D)``) keep running min/max/mean/variance (Chan's
parallel update, float64) and their values, so quantiles are exact (these columns are small).
Images keep one 256-bin histogram per channel, which gives exact min/max/mean/std/quantiles of
uint8 pixels in O(1) memory; image statistics are on the [0, 1] scale with shape ``(3, 1, 1)``
like lerobot's. Quantiles follow ``numpy.quantile`` (linear interpolation).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from tvfdit.normalize import MissingStatisticError

QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES: tuple[str, ...] = ("min", "max", "mean", "std", "count", *QUANTILES)
POLICY_STATS: tuple[str, ...] = ("min", "max", "q01", "q99", "mean", "std")


class FeatureStats:
    """Streaming statistics of a ``(N, D)`` feature; ``update`` with chunks, ``merge`` partial results."""

    def __init__(self) -> None:
        self.count = 0
        self._mean: np.ndarray | None = None
        self._m2: np.ndarray | None = None
        self._min: np.ndarray | None = None
        self._max: np.ndarray | None = None
        self._chunks: list[np.ndarray] = []

    def update(self, x: np.ndarray) -> None:
        """Add rows ``x`` (N, D) (a 1-D ``x`` is N scalars)."""
        x = np.asarray(x, dtype=np.float64)
        x = x.reshape(len(x), -1)
        if len(x) == 0:
            return
        mean, m2 = x.mean(0), ((x - x.mean(0)) ** 2).sum(0)
        self._combine(len(x), mean, m2, x.min(0), x.max(0))
        self._chunks.append(x.astype(np.float32) if x.dtype != np.float32 else x)

    def merge(self, other: FeatureStats) -> None:
        if other.count == 0:
            return
        self._combine(other.count, other._mean, other._m2, other._min, other._max)
        self._chunks.extend(other._chunks)

    def _combine(self, n: int, mean: np.ndarray, m2: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        if self.count == 0:
            self.count, self._mean, self._m2, self._min, self._max = n, mean, m2, lo, hi
            return
        total = self.count + n
        delta = mean - self._mean
        self._mean = self._mean + delta * n / total
        self._m2 = self._m2 + m2 + delta**2 * self.count * n / total
        self._min, self._max = np.minimum(self._min, lo), np.maximum(self._max, hi)
        self.count = total

    def result(self) -> dict[str, np.ndarray]:
        """``{"min", "max", "mean", "std", "count", "q01", ...}``: (D,) float64 arrays, ``count`` (1,)."""
        if self.count == 0:
            raise ValueError("no values were added to these statistics")
        values = np.concatenate(self._chunks).astype(np.float64)
        out = {
            "min": self._min,
            "max": self._max,
            "mean": self._mean,
            "std": np.sqrt(self._m2 / self.count),
            "count": np.array([self.count], dtype=np.int64),
        }
        for name, q in QUANTILES.items():
            out[name] = np.quantile(values, q, axis=0)
        return out


class ImageStats:
    """Per-channel statistics of uint8 RGB frames from 256-bin histograms (exact, O(1) memory)."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.n_frames = 0

    def update(self, frames: np.ndarray) -> None:
        """Add ``frames`` (N, H, W, 3) uint8."""
        frames = np.asarray(frames)
        for c in range(3):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)
        self.n_frames += len(frames)

    def merge(self, other: ImageStats) -> None:
        self.hist += other.hist
        self.n_frames += other.n_frames

    def result(self) -> dict[str, np.ndarray]:
        """Statistics on the [0, 1] scale, each (3, 1, 1); ``count`` is the number of frames (1,)."""
        if self.n_frames == 0:
            raise ValueError("no frames were added to these image statistics")
        levels = np.arange(256, dtype=np.float64) / 255.0
        n = self.hist.sum(1)  # (3,)
        mean = (self.hist * levels).sum(1) / n
        var = (self.hist * (levels[None] - mean[:, None]) ** 2).sum(1) / n
        nonzero = self.hist > 0
        out = {
            "min": levels[nonzero.argmax(1)],
            "max": levels[255 - nonzero[:, ::-1].argmax(1)],
            "mean": mean,
            "std": np.sqrt(var),
        }
        for name, q in QUANTILES.items():
            out[name] = np.array([_hist_quantile(h, q) for h in self.hist]) / 255.0
        out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
        count = {"count": np.array([self.n_frames], dtype=np.int64)}
        return {k: count["count"] if k == "count" else out[k] for k in STAT_NAMES}


def _hist_quantile(hist: np.ndarray, q: float) -> float:
    """``np.quantile`` (linear) of the values whose histogram over 0..255 is ``hist``."""
    cum = np.cumsum(hist)
    pos = q * (cum[-1] - 1)
    lo = int(np.floor(pos))
    v_lo = np.searchsorted(cum, lo, side="right")
    v_hi = np.searchsorted(cum, min(lo + 1, cum[-1] - 1), side="right")
    return float(v_lo + (pos - lo) * (v_hi - v_lo))


def array_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of one ``(N, D)`` array in one go (see :class:`FeatureStats`)."""
    acc = FeatureStats()
    acc.update(x)
    return acc.result()


def policy_stats(stats: Mapping[str, object], feature: str = "action") -> dict[str, np.ndarray]:
    """The statistics the policy needs (``min, max, q01, q99, mean, std``; each (A,) float32).

    ``stats`` is one feature's entry (``{"min": ..., ...}``) or a whole ``stats.json``-style mapping
    from which ``feature`` is taken. A missing statistic raises :class:`MissingStatisticError`.
    """
    if feature in stats and isinstance(stats[feature], Mapping):
        stats = stats[feature]  # type: ignore[assignment]
    missing = [k for k in POLICY_STATS if k not in stats]
    if missing:
        raise MissingStatisticError(
            f"statistics of {feature!r} lack {missing} (have {sorted(stats)}); recompute them with "
            "tvfdit.data.stats.dataset_stats(dataset) or rewrite meta/stats.json"
        )
    out = {k: np.asarray(stats[k], dtype=np.float32).reshape(-1) for k in POLICY_STATS}
    bad = [k for k, v in out.items() if not np.isfinite(v).all()]
    if bad:
        raise ValueError(f"statistics {bad} of {feature!r} contain NaN or inf; recompute them")
    return out


def dataset_stats(dataset: object, key: str = "action", episodes: Sequence[int] | None = None) -> dict:
    """Exact statistics of a low-dim column of a :class:`~tvfdit.data.lerobot_v3.LeRobotV3Dataset`.

    Reads only that parquet column (no video); ``episodes`` restricts to e.g. the training split.
    Returns :func:`policy_stats`-ready ``{"min": (D,), ..., "count": (1,)}`` (float64 arrays).
    """
    eps = dataset.episode_indices if episodes is None else list(episodes)  # type: ignore[attr-defined]
    return pooled_stats([(dataset, eps)], key)


def pooled_stats(parts: Sequence[tuple[object, Sequence[int]]], key: str = "action") -> dict:
    """:func:`dataset_stats` of the union of several datasets' episodes: ``parts`` is
    ``[(dataset, episodes), ...]``, and every frame of them counts once (a multi-task run's one set)."""
    acc = FeatureStats()
    for dataset, episodes in parts:
        for ep in episodes:
            acc.update(dataset.episode_column(key, ep))  # type: ignore[attr-defined]
    return acc.result()


def stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    """``{feature: {stat: array}}`` -> JSON-ready nested lists (``meta/stats.json`` layout)."""
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def stats_from_json(data: Mapping[str, Mapping[str, list]]) -> dict[str, dict[str, np.ndarray]]:
    """Inverse of :func:`stats_to_json` (``count`` stays int64, the rest float64)."""
    return {
        f: {k: np.asarray(v, dtype=np.int64 if k == "count" else np.float64) for k, v in s.items()}
        for f, s in data.items()
    }
