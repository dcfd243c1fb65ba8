"""Fixed-rate control loop: observe -> runner -> safety -> act, on drift-free deadlines (numpy only).

Tick k is due at ``t0 + k / rate_hz``; deadlines never accumulate error. A tick that finishes after
the next deadline is an *overrun*; if the loop falls a whole period or more behind, the missed slots
are skipped (``missed_ticks``) so that tick numbers stay tied to time, which the chunk stamps rely
on. The loop never waits for the model: the runner answers from its chunks or holds.

Nothing a robot or a model does ends the loop by itself: an observation that raises, or that is not
a finite ``qpos`` of the robot's width with the policy's camera images, is counted and not fed to
the model (the watchdog holds when they stop coming); a bad chunk is counted by the runner, and the
safety layer holds. Only a model that keeps failing (the runner's ``max_consecutive_failures``)
stops the loop, raised from :meth:`ControlLoop.run` (or :meth:`ControlLoop.join`) as
:class:`~tvfdit.runtime.async_runner.PolicyError`. However the loop ends, it calls the robot's
``stop()``.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerStats
from tvfdit.runtime.robot import Robot
from tvfdit.runtime.safety import SafetyLayer, SafetyStats
from tvfdit.runtime.spec import ObservationError


@dataclass(frozen=True)
class ControlConfig:
    """``rate_hz``: None = the robot's ``control_hz``. ``spin_s``: the last part before a deadline is
    busy-waited for precision. ``gil_switch_interval_s``: while the loop runs, Python's thread switch
    interval is lowered to this (None leaves it) so a Python-heavy model thread cannot delay a tick by
    the default 5 ms. ``realtime_priority``: run the loop's thread under SCHED_FIFO at this priority
    (1..99; Linux, needs CAP_SYS_NICE; None = normal scheduling). ``keep_samples``: timing samples
    kept for the percentiles."""

    rate_hz: float | None = None
    spin_s: float = 0.0003
    gil_switch_interval_s: float | None = 0.0005
    realtime_priority: int | None = None
    keep_samples: int = 200_000

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(
                f"ControlConfig.rate_hz={self.rate_hz!r} must be > 0 (or None for the robot's rate)"
            )
        if not 0 <= self.spin_s < 0.01:
            raise ConfigError(f"ControlConfig.spin_s={self.spin_s} must be in [0, 0.01) seconds")
        if self.gil_switch_interval_s is not None and not 0 < self.gil_switch_interval_s <= 0.005:
            raise ConfigError(
                f"ControlConfig.gil_switch_interval_s={self.gil_switch_interval_s} must be in (0, 0.005] or None"
            )
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise ConfigError(
                f"ControlConfig.realtime_priority={self.realtime_priority} must be in 1..99 or None"
            )
        if self.keep_samples < 1:
            raise ConfigError(f"ControlConfig.keep_samples={self.keep_samples} must be >= 1")


@dataclass(frozen=True)
class TickRecord:
    """One executed tick: times from the loop clock (s), what the runner proposed and what was sent."""

    tick: int
    deadline: float
    start: float
    end: float
    source: str  # "chunk" | "hold" (no chunk covers the tick) | "watchdog" | "rejected" (a bad action)
    # | "unknown" (nothing sent: no usable measurement of the robot's position yet)
    stamps: tuple[int, ...]  # chunks behind the proposed action
    proposed: np.ndarray | None  # (A,) from the runner
    command: np.ndarray | None  # (A,) sent to the robot, None if nothing was sent
    fresh_observation: bool


def _percentiles_ms(x: deque[float]) -> dict[str, float]:
    if not x:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    a = 1e3 * np.asarray(x)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


@dataclass(frozen=True)
class LoopStats:
    rate_hz: float
    ticks: int
    missed_ticks: int
    overruns: int
    sources: dict[str, int]
    stale_observations: int  # observe() returned nothing new (None or the same tick)
    observe_errors: int  # observe() raised, or returned an observation that is not usable
    last_observe_error: str | None
    period_error_ms: dict[str, float]  # |actual - nominal| interval between tick starts
    lateness_ms: dict[str, float]  # tick start - deadline
    compute_ms: dict[str, float]  # tick start -> act() returned
    runner: RunnerStats
    safety: SafetyStats

    @property
    def watchdog_share(self) -> float:
        """The share of ticks the watchdog held (0 when no tick ran)."""
        return self.safety.watchdog_ticks / self.ticks if self.ticks else 0.0

    def summary(self) -> str:
        def fmt(d: dict[str, float]) -> str:
            return f"p50 {d['p50']:.3f}  p99 {d['p99']:.3f}  max {d['max']:.3f} ms"

        r, s = self.runner, self.safety
        return "\n".join(
            [
                f"ticks {self.ticks} at {self.rate_hz:g} Hz  overruns {self.overruns}  missed {self.missed_ticks}",
                f"period error  {fmt(self.period_error_ms)}",
                f"lateness      {fmt(self.lateness_ms)}",
                f"tick compute  {fmt(self.compute_ms)}",
                f"sources {dict(self.sources)}  stale observations {self.stale_observations}  "
                f"observe errors {self.observe_errors}",
                f"model: {r.inferences} chunks, {r.infer_ms_mean:.1f} ms mean / {r.infer_ms_max:.1f} ms max, "
                f"delay {r.delay_ticks} ticks, "
                f"stale actions skipped {r.stale_actions}, stale chunks {r.stale_chunks}, "
                f"observations not inferred {r.dropped_observations}, rejected chunks {r.rejected_chunks}, "
                f"failed calls {r.failed_inferences}",
                f"safety: clamped {s.clamped_ticks}  rate-limited {s.rate_limited_ticks}  "
                f"rejected actions {s.rejected_actions}  watchdog trips {s.watchdog_trips} "
                f"({s.watchdog_ticks} ticks held, {100 * self.watchdog_share:.1f}%)  "
                f"sensor faults {s.sensor_faults}",
            ]
            + ([f"FAULT (held {s.fault_ticks} ticks): {s.fault}"] if s.fault else [])
            + ([f"last observe error: {self.last_observe_error}"] if self.last_observe_error else [])
            + ([f"last model failure: {r.last_failure}"] if r.last_failure else [])
        )


class _Tally:
    """Counters and timing samples of one run of the loop."""

    def __init__(self, keep: int, period: float) -> None:
        self.period = period
        self.period_err: deque[float] = deque(maxlen=keep)
        self.lateness: deque[float] = deque(maxlen=keep)
        self.compute: deque[float] = deque(maxlen=keep)
        self.sources: Counter[str] = Counter()
        self.ticks = self.missed = self.overruns = self.stale = self.errors = 0
        self.last_error: str | None = None
        self._prev: tuple[float, int] | None = None  # (start, tick) of the previous tick

    def add(self, r: TickRecord) -> None:
        self.ticks += 1
        self.sources[r.source] += 1
        self.lateness.append(r.start - r.deadline)
        self.compute.append(r.end - r.start)
        if self._prev is not None:
            start, tick = self._prev
            self.period_err.append(abs((r.start - start) - (r.tick - tick) * self.period))
        self._prev = (r.start, r.tick)

    def stats(self, rate_hz: float, runner: RunnerStats, safety: SafetyStats) -> LoopStats:
        return LoopStats(
            rate_hz=rate_hz,
            ticks=self.ticks,
            missed_ticks=self.missed,
            overruns=self.overruns,
            sources=dict(self.sources),
            stale_observations=self.stale,
            observe_errors=self.errors,
            last_observe_error=self.last_error,
            period_error_ms=_percentiles_ms(self.period_err),
            lateness_ms=_percentiles_ms(self.lateness),
            compute_ms=_percentiles_ms(self.compute),
            runner=runner,
            safety=safety,
        )


def _set_realtime(priority: int | None) -> tuple[int, os.sched_param] | None:
    """Put the calling thread under SCHED_FIFO; returns the previous (policy, param) to restore."""
    if priority is None:
        return None
    if not hasattr(os, "sched_setscheduler"):
        raise RuntimeError("realtime_priority needs Linux (os.sched_setscheduler); set it to None here")
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        raise RuntimeError(
            "realtime_priority needs CAP_SYS_NICE (run as a user with an rtprio limit in "
            "/etc/security/limits.conf, or as root), or set it to None"
        ) from exc
    return old


def sleep_until(deadline: float, spin_s: float, clock: Callable[[], float] = time.perf_counter) -> None:
    """Return at ``clock() >= deadline``: sleep until ``spin_s`` before it, then spin (a sleep
    overshoots by scheduler slack, a spin does not)."""
    while True:
        remaining = deadline - clock()
        if remaining <= 0:
            return
        if remaining > spin_s:
            time.sleep(remaining - spin_s)


class ControlLoop:
    """Drives ``robot`` with ``runner`` through ``safety`` at a fixed rate (see the module docstring)."""

    def __init__(
        self,
        robot: Robot,
        runner: AsyncPolicyRunner,
        safety: SafetyLayer | None = None,
        config: ControlConfig | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.robot, self.runner = robot, runner
        self.safety = safety or SafetyLayer(robot.description)
        self.config = config or ControlConfig()
        self.rate_hz = float(self.config.rate_hz or robot.description.control_hz)
        self.on_tick, self.clock = on_tick, clock
        if runner.spec.action_dim != robot.description.action_dim:
            raise ValueError(
                f"the policy outputs {runner.spec.action_dim} actions, the robot takes {robot.description.action_dim}"
            )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._result: LoopStats | BaseException | None = None

    # ---- background use -------------------------------------------------------------------

    def start(self, max_ticks: int | None = None, duration_s: float | None = None) -> ControlLoop:
        """Run in a background thread; :meth:`stop` then :meth:`join` to get the stats (or the error)."""
        if self._thread is not None:
            raise RuntimeError("ControlLoop.start() while already running")

        def target() -> None:
            try:
                self._result = self.run(max_ticks, duration_s)
            except BaseException as exc:
                self._result = exc

        self._thread = threading.Thread(target=target, name="tvfdit-control", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Ask the loop to end after the current tick (safe from any thread, or from ``on_tick``)."""
        self._stop.set()

    def join(self, timeout: float | None = None) -> LoopStats:
        if self._thread is None:
            raise RuntimeError("ControlLoop.join() without start()")
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"control loop still running after {timeout} s; call stop() first")
        self._thread, result = None, self._result
        if isinstance(result, BaseException):
            raise result
        assert result is not None
        return result

    # ---- the loop -------------------------------------------------------------------------

    def _sleep_until(self, deadline: float) -> None:
        sleep_until(deadline, self.config.spin_s, self.clock)

    def run(self, max_ticks: int | None = None, duration_s: float | None = None) -> LoopStats:
        """Run until ``max_ticks`` ticks, ``duration_s`` seconds or :meth:`stop`; returns the stats."""
        if max_ticks is None and duration_s is None:
            raise ValueError("ControlLoop.run needs max_ticks or duration_s (or use start() and stop())")
        old_switch = sys.getswitchinterval()
        old_sched = _set_realtime(self.config.realtime_priority)
        if self.config.gil_switch_interval_s is not None:
            sys.setswitchinterval(self.config.gil_switch_interval_s)
        self._stop.clear()
        self.safety.reset()
        try:
            self.runner.start()
            return self._run(max_ticks, duration_s)
        finally:
            try:
                self.robot.stop()  # a real arm holds or brakes: nothing more will be commanded
            finally:
                self.runner.stop()
                sys.setswitchinterval(old_switch)
                if old_sched is not None:
                    os.sched_setscheduler(0, *old_sched)

    def _check(self, obs: Any) -> str | None:
        """Why ``obs`` cannot be used (None if it can): a mapping with a finite ``qpos`` (A,). The
        images are checked by the runner's frame history (an ObservationError)."""
        if not isinstance(obs, Mapping):
            return f"observation is a {type(obs).__name__}, not a mapping"
        try:
            qpos = np.asarray(obs.get("qpos"), dtype=np.float32)
        except (TypeError, ValueError) as exc:
            return f"qpos is not numeric: {exc}"
        if qpos.shape != (self.robot.description.action_dim,):
            return f"qpos has shape {qpos.shape}, the robot has {self.robot.description.action_dim} joints"
        if not np.all(np.isfinite(qpos)):
            return f"qpos is not finite: {qpos.tolist()}"
        if not isinstance(obs.get("images"), Mapping):
            return "observation has no 'images' mapping {camera: uint8 (H, W, 3)}"
        return None

    def _observe(self, k: int, start: float, tally: _Tally) -> bool:
        """Read the robot; feed a fresh, usable observation to the runner. Returns whether it did."""
        try:
            obs = self.robot.observe()
        except Exception as exc:  # a camera timeout must not stop the arm's loop: the watchdog acts
            obs, tally.last_error = None, f"{type(exc).__name__}: {exc}"
            tally.errors += 1
        if obs is None or (isinstance(obs, Mapping) and "tick" in obs and obs["tick"] == self._last_obs_tick):
            tally.stale += 1
            return False
        problem = self._check(obs)
        if problem is None:
            try:
                self.runner.observe(k, obs)  # raises ObservationError for a wrong camera image
            except ObservationError as exc:
                problem = str(exc)
        if problem is not None:
            tally.errors += 1
            tally.last_error = f"unusable observation: {problem}"
            return False
        self._last_obs_tick, self._last_obs_time = obs.get("tick"), start
        self._qpos = np.asarray(obs["qpos"], dtype=np.float32)
        return True

    def _tick(self, k: int, deadline: float, tally: _Tally) -> TickRecord:
        start = self.clock()
        fresh = self._observe(k, start, tally)
        result = self.runner.action(k)  # raises PolicyError if the model thread failed
        safe = self.safety.step(
            k,
            result.action,
            self._qpos if fresh else None,  # a reading counts once: a stale repeat proves nothing
            observation_age_s=start - self._last_obs_time,
            action_age_s=self.runner.seconds_since_chunk(),
            has_chunk=self.runner.has_chunk,
            now=start,  # the loop's clock: the speed limit is per second of it
        )
        if safe.command is not None:
            self.robot.act(safe.command)
        end = self.clock()
        source = result.source if safe.kind in ("action", "hold") else safe.kind
        if safe.kind == "none":
            source = "unknown"
        return TickRecord(k, deadline, start, end, source, result.stamps, result.action, safe.command, fresh)

    def _run(self, max_ticks: int | None, duration_s: float | None) -> LoopStats:
        period = 1.0 / self.rate_hz
        tally = _Tally(self.config.keep_samples, period)
        t0 = self.clock()
        self._last_obs_tick, self._last_obs_time, self._qpos = None, t0, None
        end_time = None if duration_s is None else t0 + duration_s
        k = 0
        while not self._stop.is_set() and (max_ticks is None or tally.ticks < max_ticks):
            deadline = t0 + k * period  # drift-free: never derived from the previous tick's time
            if end_time is not None and deadline >= end_time:
                break
            self._sleep_until(deadline)
            record = self._tick(k, deadline, tally)
            tally.add(record)
            if self.on_tick is not None:
                self.on_tick(record)
            k += 1
            now = self.clock()
            if now > t0 + k * period:  # finished after the next deadline
                tally.overruns += 1
                behind = int((now - t0) / period)  # the slot now in progress
                if behind > k:
                    tally.missed += behind - k
                    k = behind
        return tally.stats(self.rate_hz, self.runner.stats(), self.safety.stats)
