"""Temporal ensembling of action chunks (numpy only; the torch-free client imports this).

A chunk is stamped with the control tick of the observation it was predicted from: the chunk
``(stamp, actions)`` with ``actions`` of shape (H, A) gives the action for tick ``stamp + h`` at
row ``h``, so it *covers* ticks ``stamp .. stamp + H - 1``.

The action for tick k is the weighted average of every chunk that covers k (ACT's temporal
ensembling): with the covering chunks sorted oldest first, chunk i gets weight ``w_i = exp(-m * i)``
(i = 0 the oldest), so a positive m favours the older chunks, as in ACT. ``mode="newest"`` uses
the newest covering chunk only.

``mode="rtc"`` (real-time chunking) executes the newest chunk too, but each request carries the
newest chunk's remaining actions and the delay ``d`` the buffer measured (:meth:`ChunkBuffer.prefix`),
and the model continues that chunk (:func:`tvfdit.flow.guided_euler_sample`): the first ``d`` actions,
executed from the old chunk while the new one is computed, are frozen, the rest of the overlap is
softly guided, so the switch to the new chunk does not jump.

The delay is measured, not configured: a chunk stamped ``s`` that arrives when tick ``k - 1`` was
the last executed has waited ``d = k - s`` ticks (the actions it could not act on). The estimate for
the next request is the largest of the last ``DELAY_WINDOW`` measured delays (conservative: freezing
one action too many costs less than guiding one the robot has already executed).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tvfdit.config import ConfigError

EnsembleMode = Literal["temporal", "newest", "rtc"]
_MODES = ("temporal", "newest", "rtc")
DELAY_WINDOW = 8  # measured delays the estimate looks back on


class BadChunkError(ValueError):
    """A chunk that is not a finite (H, A) array: the policy's output is broken for this observation."""


@dataclass(frozen=True)
class EnsembleConfig:
    """How the chunks that cover a tick are combined.

    ``mode``: ``"temporal"`` (exp-weighted average, the paper's default), ``"newest"``, or ``"rtc"``
    (the newest chunk, computed as a guided continuation of the one before).
    ``m``: the exponent of the temporal weights ``exp(-m * i)``; 0 is a plain mean.
    """

    mode: EnsembleMode = "temporal"
    m: float = 0.01

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ConfigError(f"EnsembleConfig.mode={self.mode!r} is not one of {list(_MODES)}")
        if not np.isfinite(self.m) or self.m < 0:
            raise ConfigError(
                f"EnsembleConfig.m={self.m!r} must be a finite number >= 0 (the paper uses 0.01)"
            )


def ensemble_weights(n: int, m: float) -> np.ndarray:
    """Normalised weights (n,) float64 for n covering chunks, oldest first: ``exp(-m * i) / sum``."""
    if n < 1:
        raise ValueError(f"ensemble_weights needs n >= 1 chunks, got n={n}")
    w = np.exp(-m * np.arange(n, dtype=np.float64))
    return w / w.sum()


def covering(chunks: Sequence[tuple[int, np.ndarray]], tick: int) -> list[tuple[int, np.ndarray]]:
    """The chunks ``(stamp, (H, A))`` that cover ``tick``, sorted oldest (smallest stamp) first."""
    hits = [(s, a) for s, a in chunks if s <= tick < s + a.shape[0]]
    return sorted(hits, key=lambda c: c[0])


def ensemble_action(
    chunks: Sequence[tuple[int, np.ndarray]], tick: int, config: EnsembleConfig = EnsembleConfig()
) -> np.ndarray | None:
    """The action (A,) float32 for ``tick`` from chunks ``(stamp, actions (H, A))``; None if none covers it."""
    hits = covering(chunks, tick)
    if not hits:
        return None
    rows = np.stack([a[tick - s] for s, a in hits]).astype(np.float64)  # (n, A), oldest first
    if config.mode != "temporal":  # newest and rtc
        return rows[-1].astype(np.float32)
    w = ensemble_weights(len(hits), config.m)
    return (w @ rows).astype(np.float32)


@dataclass(frozen=True)
class BufferedAction:
    """What the buffer has for one tick: the action (A,) and the stamps of the chunks behind it."""

    action: np.ndarray
    stamps: tuple[int, ...]


class ChunkBuffer:
    """Thread-safe store of stamped chunks; one writer (inference) and one reader (control).

    ``add`` is called when a chunk arrives, ``action(k)`` when tick k is executed. Actions for ticks
    that were already executed when a chunk arrived are skipped (counted in ``stale_actions``), and a
    chunk that arrives entirely in the past is dropped (``stale_chunks``). Every chunk's delay (the
    ticks it arrived late) is kept for :meth:`delay_estimate`.
    """

    def __init__(self, chunk_size: int, action_dim: int, config: EnsembleConfig = EnsembleConfig()) -> None:
        if chunk_size < 1 or action_dim < 1:
            raise ValueError(
                f"ChunkBuffer needs chunk_size >= 1 and action_dim >= 1, got {chunk_size}, {action_dim}"
            )
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.config = config
        self._lock = threading.Lock()
        self._chunks: list[tuple[int, np.ndarray]] = []
        self._last_executed: int | None = None
        self.stale_actions = 0
        self.stale_chunks = 0
        self._delays: deque[int] = deque(maxlen=DELAY_WINDOW)

    def add(self, stamp: int, actions: np.ndarray) -> int:
        """Store a chunk (H, A) predicted from the observation of tick ``stamp``; returns #actions skipped."""
        try:
            actions = np.asarray(actions, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise BadChunkError(f"chunk for tick {stamp} is not a numeric array: {exc}") from exc
        if actions.shape != (self.chunk_size, self.action_dim):
            raise BadChunkError(
                f"chunk for tick {stamp} has shape {actions.shape}, expected (H, A) = "
                f"({self.chunk_size}, {self.action_dim}); check the policy's chunk_size and action_dim"
            )
        if not np.all(np.isfinite(actions)):
            raise BadChunkError(f"chunk for tick {stamp} contains NaN or inf; the policy output is broken")
        with self._lock:
            past = 0 if self._last_executed is None else self._last_executed - stamp + 1
            skipped = int(min(max(past, 0), self.chunk_size))
            self._delays.append(skipped)
            self.stale_actions += skipped
            if skipped == self.chunk_size:
                self.stale_chunks += 1
                return skipped
            self._chunks.append((int(stamp), actions))
        return skipped

    def action(self, tick: int) -> BufferedAction | None:
        """The ensembled action for ``tick`` (A,) float32, or None if no chunk covers it.

        Marks ``tick`` as executed and forgets chunks that end before it.
        """
        with self._lock:
            self._last_executed = tick if self._last_executed is None else max(self._last_executed, tick)
            self._chunks = [(s, a) for s, a in self._chunks if s + self.chunk_size > tick]
            hits = covering(self._chunks, tick)
        if not hits:
            return None
        action = ensemble_action(hits, tick, self.config)
        assert action is not None
        used = hits if self.config.mode == "temporal" else hits[-1:]
        return BufferedAction(action, tuple(s for s, _ in used))

    def newest_stamp(self) -> int | None:
        with self._lock:
            return max((s for s, _ in self._chunks), default=None)

    def delay_estimate(self) -> int:
        """The delay in ticks to plan the next chunk for: the largest of the last ``DELAY_WINDOW``
        chunks' measured delays (0 before any chunk arrived)."""
        with self._lock:
            return max(self._delays, default=0)

    def prefix(self, tick: int) -> tuple[np.ndarray, int] | None:
        """What a chunk requested from the observation of ``tick`` continues (``mode="rtc"``): the
        newest chunk's actions from ``tick`` on (R, A) float32 and :meth:`delay_estimate`; None when no
        chunk covers ``tick``."""
        with self._lock:
            newest = max(self._chunks, key=lambda c: c[0], default=None)
            delay = max(self._delays, default=0)
        if newest is None or not newest[0] <= tick < newest[0] + self.chunk_size:
            return None
        stamp, actions = newest
        return actions[tick - stamp :].copy(), delay

    def clear(self) -> None:
        with self._lock:
            self._chunks.clear()
            self._last_executed = None
            self._delays.clear()
