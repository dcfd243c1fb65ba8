"""Asynchronous inference: a model thread that always works on the newest observation (numpy only).

The control side calls ``observe(k, obs)`` and ``action(k)`` once per tick; neither waits for the
model. The inference thread takes the newest pending observation, runs ``infer(model_input) ->
(H, A)`` and stores the chunk stamped with that observation's tick in a :class:`ChunkBuffer`, which
skips the actions that are already in the past. When no chunk covers tick k, ``action(k)`` holds the
last command and says so (``source="hold"``). With ``ensemble.mode="rtc"`` each model input also
carries the newest chunk's remaining actions and the delay the buffer measured
(:meth:`~tvfdit.runtime.ensemble.ChunkBuffer.prefix`), for a guided continuation.

A model call that raises, or returns a chunk that is not a finite (H, A) array, is counted and
skipped: the control side holds (through the safety layer) and the thread goes on with the next
observation. Only ``max_consecutive_failures`` failures in a row (or an exception that is not an
``Exception``, such as KeyboardInterrupt) end the thread; the control side then gets a
:class:`PolicyError`.

:meth:`AsyncPolicyRunner.stop` waits ``stop_timeout_s`` for a model call in flight;
:meth:`AsyncPolicyRunner.join` waits for it to end, and the interpreter's exit does so for every
runner still busy: the thread is a daemon, and a daemon stopped by the exit inside a torch call
aborts the process ("terminate called without an active exception", SIGABRT).

``infer`` is any callable taking the model input of :mod:`tvfdit.runtime.spec`: a local torch
policy (:class:`tvfdit.runtime.policy_io.PolicyInference`) or a remote one
(:meth:`tvfdit.client.PolicyClient.infer_chunk`), so both sides share these semantics.
"""

from __future__ import annotations

import atexit
import sys
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.runtime.ensemble import BadChunkError, ChunkBuffer, EnsembleConfig
from tvfdit.runtime.spec import FrameHistory, PolicySpec

InferFn = Callable[[dict[str, Any]], np.ndarray]
_runners: weakref.WeakSet[AsyncPolicyRunner] = weakref.WeakSet()


@atexit.register
def _join_at_exit() -> None:
    """Join every runner still busy (:meth:`AsyncPolicyRunner.join`) before the interpreter goes on
    to stop its daemon threads wherever they are."""
    for runner in list(_runners):
        if runner.busy:
            print("waiting for the model's call in flight to end", file=sys.stderr, flush=True)
            runner.join()


class PolicyError(RuntimeError):
    """The inference thread failed; ``__cause__`` is the model's exception."""


@dataclass(frozen=True)
class RunnerConfig:
    """``prompt``: the task instruction sent with every observation. ``stop_timeout_s``: how long
    ``stop()`` waits for an inference call in flight. ``max_consecutive_failures``: model calls in a
    row that may raise or return a bad chunk before the runner gives up (a broken model, not a glitch)."""

    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    prompt: str = ""
    stop_timeout_s: float = 2.0
    max_consecutive_failures: int = 20

    def __post_init__(self) -> None:
        if not isinstance(self.ensemble, EnsembleConfig):
            raise ConfigError(
                f"RunnerConfig.ensemble must be an EnsembleConfig, got {type(self.ensemble).__name__}"
            )
        if not isinstance(self.prompt, str):
            raise ConfigError(f"RunnerConfig.prompt must be a str, got {type(self.prompt).__name__}")
        if not self.stop_timeout_s > 0:
            raise ConfigError(f"RunnerConfig.stop_timeout_s={self.stop_timeout_s} must be > 0 seconds")
        if not (isinstance(self.max_consecutive_failures, int) and self.max_consecutive_failures >= 1):
            raise ConfigError(
                f"RunnerConfig.max_consecutive_failures={self.max_consecutive_failures!r} must be an int >= 1"
            )


@dataclass(frozen=True)
class ActionResult:
    """The runner's answer for one tick.

    ``action`` (A,) float32, or None when holding before any chunk arrived (hold the robot where it
    is). ``source`` is ``"chunk"`` (from the chunks stamped ``stamps``) or ``"hold"`` (no chunk covers
    the tick: the last command repeated).
    """

    tick: int
    action: np.ndarray | None
    source: Literal["chunk", "hold"]
    stamps: tuple[int, ...] = ()


@dataclass(frozen=True)
class RunnerStats:
    observations: int  # observe() calls
    dropped_observations: int  # replaced by a newer one before the model took them
    inferences: int  # completed model calls
    chunk_actions: int  # ticks answered from a chunk
    holds: int  # ticks answered with a hold
    stale_actions: int  # chunk rows skipped because their tick had passed on arrival
    stale_chunks: int  # chunks that arrived entirely in the past
    infer_ms_mean: float
    infer_ms_max: float
    rejected_chunks: int = 0  # chunks that were not finite (H, A) arrays
    failed_inferences: int = 0  # model calls that raised
    last_failure: str | None = None  # the newest of those two, as text
    delay_ticks: int = 0  # the buffer's delay estimate: ticks from an observation to its chunk


class AsyncPolicyRunner:
    """Runs ``infer`` in a thread on the newest observation; answers ``action(k)`` without waiting."""

    def __init__(
        self,
        infer: InferFn,
        spec: PolicySpec,
        config: RunnerConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.infer, self.spec, self.config = infer, spec, config or RunnerConfig()
        self.clock = clock
        self.buffer = ChunkBuffer(spec.chunk_size, spec.action_dim, self.config.ensemble)
        self.history = FrameHistory(spec)
        self._cond = threading.Condition()
        self._pending: tuple[int, int, dict[str, Any]] | None = None  # (epoch, tick, parts)
        self._epoch = 0
        self._stop = False
        self._thread: threading.Thread | None = None
        self._busy: threading.Thread | None = None  # a thread stop() gave up waiting for
        _runners.add(self)
        self._error: BaseException | None = None
        self._last_action: np.ndarray | None = None
        self._last_chunk_time = clock()
        self._got_chunk = False
        self._n = dict(
            observations=0, dropped=0, inferences=0, chunk_actions=0, holds=0, rejected=0, failed=0
        )
        self._consecutive_failures = 0
        self._last_failure: str | None = None
        self._infer_s_sum = 0.0
        self._infer_s_max = 0.0

    # ---- lifecycle ------------------------------------------------------------------------

    def start(self) -> AsyncPolicyRunner:
        if self._thread is not None:
            raise RuntimeError("AsyncPolicyRunner.start() called twice; create a new runner or stop() first")
        self._stop = False
        self._last_chunk_time = self.clock()
        self._thread = threading.Thread(target=self._loop, name="tvfdit-inference", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> bool:
        """Stop the inference thread; False if a model call was still running after ``stop_timeout_s``."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        thread, self._thread = self._thread, None
        if thread is None:
            return True
        thread.join(self.config.stop_timeout_s)
        if thread.is_alive():
            self._busy = thread
            warnings.warn(
                "inference thread still busy after stop(); join() waits for its model call to end "
                "(and the process does so before it exits)",
                stacklevel=2,
            )
            return False
        return True

    @property
    def busy(self) -> bool:
        """Whether the inference thread is still running (started and not stopped, or a model call
        that :meth:`stop` gave up waiting for)."""
        return any(t is not None and t.is_alive() for t in (self._thread, self._busy))

    def join(self, timeout: float | None = None) -> bool:
        """Stop the inference thread and wait for its model call in flight, however long it takes
        (None) or ``timeout`` s; True when the thread has ended. A process must not exit while a
        call runs: a daemon thread stopped by the interpreter's exit inside a torch op aborts the
        process (SIGABRT). At exit every runner still busy is joined (a line on stderr says so)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        for thread in (self._thread, self._busy):
            if thread is not None:
                thread.join(timeout)
        if self.busy:
            return False
        self._thread = self._busy = None
        return True

    def __enter__(self) -> AsyncPolicyRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def reset(self) -> None:
        """Forget frames, chunks and the held command (new episode). Chunks in flight are discarded."""
        with self._cond:
            self._epoch += 1
            self._pending = None
            self.history.clear()
            self.buffer.clear()
            self._last_action = None
            self._last_chunk_time = self.clock()
            self._got_chunk = False

    # ---- control side (never waits for the model) -----------------------------------------

    def observe(self, tick: int, observation: Mapping[str, Any]) -> None:
        """Record the robot observation of ``tick`` (images (H, W, 3) per camera, ``qpos`` (S,))."""
        self.raise_if_failed()
        self.history.push(observation["images"])
        parts: dict[str, Any] = {"frames": self.history.snapshot()}
        if self.spec.state_dim > 0:
            qpos = np.asarray(observation["qpos"], dtype=np.float32)
            parts["state"] = qpos[: self.spec.state_dim].copy()
        with self._cond:
            if self._pending is not None:
                self._n["dropped"] += 1
            self._pending = (self._epoch, int(tick), parts)
            self._n["observations"] += 1
            self._cond.notify()

    def action(self, tick: int) -> ActionResult:
        """The action for ``tick``: ensembled from the chunks that cover it, or a reported hold."""
        self.raise_if_failed()
        got = self.buffer.action(tick)
        if got is not None:
            self._last_action = got.action
            self._n["chunk_actions"] += 1
            return ActionResult(tick, got.action, "chunk", got.stamps)
        self._n["holds"] += 1
        return ActionResult(tick, self._last_action, "hold")

    @property
    def has_chunk(self) -> bool:
        """Whether a (not entirely stale) chunk has arrived since start/reset."""
        return self._got_chunk

    def seconds_since_chunk(self) -> float:
        """Time since the last chunk that was not entirely stale arrived (or since start/reset)."""
        return self.clock() - self._last_chunk_time

    @property
    def error(self) -> BaseException | None:
        return self._error

    def raise_if_failed(self) -> None:
        if self._error is not None:
            if isinstance(self._error, PolicyError):
                raise self._error
            raise PolicyError(f"the inference thread failed: {self._error!r}") from self._error

    def stats(self) -> RunnerStats:
        n = self._n
        return RunnerStats(
            observations=n["observations"],
            dropped_observations=n["dropped"],
            inferences=n["inferences"],
            chunk_actions=n["chunk_actions"],
            holds=n["holds"],
            stale_actions=self.buffer.stale_actions,
            stale_chunks=self.buffer.stale_chunks,
            infer_ms_mean=1e3 * self._infer_s_sum / max(n["inferences"], 1),
            infer_ms_max=1e3 * self._infer_s_max,
            rejected_chunks=n["rejected"],
            failed_inferences=n["failed"],
            last_failure=self._last_failure,
            delay_ticks=self.buffer.delay_estimate(),
        )

    # ---- inference thread -----------------------------------------------------------------

    def _model_input(self, tick: int, parts: dict[str, Any]) -> dict[str, Any]:
        model_input: dict[str, Any] = {
            "images": FrameHistory.stack(parts["frames"]),  # {camera: (T, H, W, 3)}
            "prompt": self.config.prompt,
            "tick": tick,
        }
        if "state" in parts:
            model_input["state"] = parts["state"]
        if self.config.ensemble.mode == "rtc":
            prefix = self.buffer.prefix(tick)
            if prefix is not None:
                model_input["previous_actions"], model_input["delay"] = prefix
        return model_input

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                assert self._pending is not None
                epoch, tick, parts = self._pending
                self._pending = None
            t0 = time.perf_counter()
            try:
                chunk = self.infer(self._model_input(tick, parts))  # (H, A)
                dt = time.perf_counter() - t0
                with self._cond:
                    if epoch != self._epoch:
                        continue  # reset() while this call was in flight
                    skipped = self.buffer.add(tick, chunk)  # raises BadChunkError
                    if skipped < self.spec.chunk_size:
                        self._last_chunk_time = self.clock()
                        self._got_chunk = True
            except Exception as exc:  # counted; the control side holds, the next observation is tried
                if self._failed(tick, exc):
                    return
                continue
            except BaseException as exc:  # KeyboardInterrupt and the like: surfaced by raise_if_failed()
                self._error = exc
                return
            self._consecutive_failures = 0
            self._n["inferences"] += 1
            self._infer_s_sum += dt
            self._infer_s_max = max(self._infer_s_max, dt)

    def _failed(self, tick: int, exc: Exception) -> bool:
        """Count a failed model call; True when it is one too many in a row (the thread ends)."""
        self._n["rejected" if isinstance(exc, BadChunkError) else "failed"] += 1
        self._last_failure = f"tick {tick}: {type(exc).__name__}: {exc}"
        self._consecutive_failures += 1
        if self._consecutive_failures < self.config.max_consecutive_failures:
            return False
        err = PolicyError(
            f"{self._consecutive_failures} model calls in a row failed; the last: {self._last_failure}"
        )
        err.__cause__ = exc
        self._error = err
        return True
