"""A fake model for tests and benchmarks of the runtime: any latency, stalls, failures (numpy only).

With ``encode_ticks=True`` (default) the chunk for the observation of tick t has, in row h,
``[t + h, t, h, 0, ...]``: column 0 is the tick the row is meant for, so any ensemble of chunks
gives exactly k for tick k, and a held command shows up as a value that is not k. Otherwise the
chunk is a slow sine around ``home`` (for driving a robot in a benchmark).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tvfdit.runtime.spec import PolicySpec


class FakeModel:
    """``infer(model_input) -> (H, A)`` taking ``latency_s`` seconds (a number, or a function of
    the call index and the tick) that waits for ``gate`` if given and raises on call ``fail_at``."""

    def __init__(
        self,
        spec: PolicySpec,
        latency_s: float | Callable[[int, int], float] = 0.0,
        gate: threading.Event | None = None,
        fail_at: int | None = None,
        encode_ticks: bool = True,
        home: np.ndarray | None = None,
        rate_hz: float = 50.0,
    ) -> None:
        self.spec, self.latency_s, self.gate, self.fail_at = spec, latency_s, gate, fail_at
        self.encode_ticks, self.rate_hz = encode_ticks, rate_hz
        self.home = np.zeros(spec.action_dim, np.float32) if home is None else np.asarray(home, np.float32)
        self.calls: list[tuple[int, float, float]] = []  # (tick, start, end) per call, perf_counter
        self._lock = threading.Lock()

    def __call__(self, model_input: dict[str, Any]) -> np.ndarray:
        t0 = time.perf_counter()
        tick = int(model_input.get("tick", 0))
        index = len(self.calls)
        if self.fail_at is not None and index >= self.fail_at:
            raise RuntimeError(f"fake model failure on call {index}")
        for cam in self.spec.cameras:  # touch the input like a real model would
            assert model_input["images"][cam].shape == (self.spec.n_frames, *self.spec.image_size, 3)
        if self.gate is not None and not self.gate.wait(timeout=60.0):
            raise TimeoutError("FakeModel gate was never opened")
        latency = self.latency_s(index, tick) if callable(self.latency_s) else self.latency_s
        if latency > 0:
            time.sleep(max(latency - (time.perf_counter() - t0), 0.0))
        h = np.arange(self.spec.chunk_size, dtype=np.float32)
        out = np.zeros((self.spec.chunk_size, self.spec.action_dim), np.float32)  # (H, A)
        if self.encode_ticks:
            out[:, 0] = tick + h
            if self.spec.action_dim > 1:
                out[:, 1] = tick
            if self.spec.action_dim > 2:
                out[:, 2] = h
        else:
            phase = 2 * np.pi * 0.5 * (tick + h) / self.rate_hz
            out[:] = self.home + 0.1 * np.sin(phase)[:, None]
        with self._lock:
            self.calls.append((tick, t0, time.perf_counter()))
        return out
