"""Safety layer between the policy and the robot: joint limits, speed limits, sensor checks, watchdog.

Numpy only. Every limit comes from the :class:`~tvfdit.runtime.robot.RobotDescription`. Per tick,
:meth:`SafetyLayer.step` turns the proposed action (or None: hold) and the newest joint reading (or
None: no new one) into the command that is sent. Whatever it is given (NaN or inf anywhere, a wrong
shape, glitched readings, a clock that jumps, no measurement at all), every command it returns
satisfies these invariants, checked by fault-injection tests:

1. *finite*: every value is a finite float32;
2. *within limits*: every joint is within ``[joint_low, joint_high]``, or, for a joint that started
   outside them (by at most ``measurement_margin``), strictly closer to them than the previous command
   by the speed limit's step (or inside);
3. *speed-limited in time*: ``|command - reference| <= max_velocity * min(dt, period)`` per joint,
   exactly in float32, where the reference is the previous command sent and ``dt`` the time since it
   was sent (``period`` = one control period of the description: a loop that stalls never earns a
   bigger step). The first command's reference is a *proven* measurement and its ``dt`` one period;
4. *proven start*: the first command starts from a measurement only after ``settle_readings``
   successive readings each lay inside the limits (with ``measurement_margin``) and agreed with the one
   before within what the joint can move between them (``max_velocity * (dt + period)``); the start
   is their per-joint median, so one glitched reading among them cannot move the arm. Until then
   nothing is sent (the robot is where nobody knows);
5. *the arm follows*: every later reading is compared with the last command sent and with the previous
   reading. A reading outside the limits or one that jumps faster than the joint can move is a sensor
   fault (reported, and never used). When the readings stay unusable, or the arm stays further than
   ``tracking_tolerance`` from the command (a collision, a dead motor, a wrong robot), for
   ``tracking_timeout_s``, the layer latches a *fault*: it holds the last command (no new motion)
   until :meth:`SafetyLayer.reset`, and reports which joints. Grippers (a joint named ``*gripper*``)
   are exempt from the tracking bound: a grasp stops the fingers short of their command by design.

The stages of a tick:

1. watchdog: if no fresh observation for ``observation_timeout_s``, or no new chunk for
   ``action_timeout_s`` (``startup_timeout_s`` before the first one), hold position and report it; it
   clears by itself when both come back (an age that is not a finite number counts as too old);
2. an action that is not a finite (A,) vector is rejected: the tick holds and the reason is reported;
3. the reading is judged (invariants 4 and 5); a latched fault holds;
4. the target (the action, or the reference when holding) is clipped to the joint limits and its
   change from the reference limited by the speed limit over the time since the last command.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.runtime.robot import RobotDescription

CommandKind = Literal["action", "hold", "watchdog", "rejected", "fault", "none"]


def clamp_to_limits(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, int]:
    """Clip (A,) to ``[low, high]``; returns the clipped action and how many joints were clipped."""
    out = np.clip(action, low, high)
    return out, int(np.count_nonzero(out != action))


def limit_rate(action: np.ndarray, previous: np.ndarray, max_delta: np.ndarray) -> tuple[np.ndarray, int]:
    """Limit ``|action - previous|`` to ``max_delta`` per joint (A,); returns it and #joints limited.

    Joints within the limit come back exactly as asked; a limited joint moves ``max_delta`` towards the
    action, rounded towards ``previous`` where the result's dtype would overshoot, so the bound holds
    exactly (compared in float64).
    """
    dtype = np.result_type(action, previous)
    a, p, m = (np.asarray(v, dtype=np.float64) for v in (action, previous, max_delta))
    over = np.abs(a - p) > m  # only these change (no float round-off elsewhere)
    out = np.where(over, p + np.clip(a - p, -m, m), a).astype(dtype)
    prev = np.asarray(previous, dtype=dtype)
    for _ in range(4):  # previous + max_delta may round past the bound by an ulp
        past = np.abs(out.astype(np.float64) - p) > m
        if not past.any():
            break
        out = np.where(past, np.nextafter(out, prev), out)
    return out, int(np.count_nonzero(over))


def outside_distance(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """How far each joint of (A,) lies outside ``[low, high]`` (0 inside)."""
    return np.maximum(low - x, 0) + np.maximum(x - high, 0)


@dataclass(frozen=True)
class SafetyConfig:
    """Watchdog timeouts in seconds, and the sensor checks (module docstring, invariants 4 and 5).

    ``measurement_margin``: the share of a joint's range by which a reading may lie outside the joint's
    limits (encoder offset, calibration) and still count; a reading further out is a sensor fault.
    ``settle_readings``: successive agreeing readings needed before the first command.
    ``tracking_tolerance``: how far (rad, or the joint's unit) the arm may stay from the last command
    before it counts as not following; ``tracking_timeout_s``: for how long, or for how long the
    readings may stay unusable, before the layer latches a fault and holds.
    """

    observation_timeout_s: float = 0.2
    action_timeout_s: float = 0.5
    startup_timeout_s: float = 30.0
    measurement_margin: float = 0.02
    settle_readings: int = 3
    tracking_tolerance: float = 0.5
    tracking_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("observation_timeout_s", "action_timeout_s", "startup_timeout_s", "tracking_timeout_s",
                     "tracking_tolerance"):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ConfigError(f"SafetyConfig.{name}={value!r} must be a positive finite number")
        m = self.measurement_margin
        if isinstance(m, bool) or not (isinstance(m, (int, float)) and np.isfinite(m) and 0 <= m <= 0.5):
            raise ConfigError(
                f"SafetyConfig.measurement_margin={m!r} must be a share in [0, 0.5] of each joint's range "
                "(0.02 trusts readings up to 2% of the range outside the limits)"
            )
        n = self.settle_readings
        if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 100:
            raise ConfigError(
                f"SafetyConfig.settle_readings={n!r} must be an integer in 2..100 (successive readings that "
                "must agree before the first command)"
            )


@dataclass(frozen=True)
class SafetyEvent:
    """A watchdog trip or clear, a rejected action, a sensor fault or a latched fault, at tick ``tick``."""

    tick: int
    kind: str  # "watchdog_trip" | "watchdog_clear" | "rejected_action" | "bad_measurement" | "fault"
    reason: str


@dataclass(frozen=True)
class SafeCommand:
    """The command to send (A,) float32, or None when the robot's position is unknown (send nothing).

    ``kind``: ``"action"`` (the proposed action went through, maybe clamped and slowed), ``"hold"``
    (nothing proposed: the reference is held), ``"watchdog"`` (the watchdog holds), ``"rejected"`` (a
    bad action was replaced by a hold), ``"fault"`` (a latched fault holds) or ``"none"`` (nothing
    sent). ``reference`` (A,) is what the speed limit was applied against: the previous command, or the
    proven measurement for the first. ``max_step`` (A,) is the change allowed this tick.
    """

    command: np.ndarray | None
    held: str | None = None  # why the position was held, None if the action went through
    clamped: int = 0  # joints clipped to a limit
    rate_limited: int = 0  # joints slowed down
    kind: CommandKind = "action"
    reference: np.ndarray | None = None
    max_step: np.ndarray | None = None


@dataclass
class SafetyStats:
    clamped_ticks: int = 0
    rate_limited_ticks: int = 0
    watchdog_trips: int = 0
    watchdog_ticks: int = 0  # ticks spent holding because of the watchdog
    rejected_actions: int = 0  # non-finite or wrong-shape actions replaced by a hold
    unknown_position_ticks: int = 0  # ticks with nothing sent: no proven measurement and no command yet
    sensor_faults: int = 0  # readings refused: not finite, outside the limits, or a jump too fast
    fault_ticks: int = 0  # ticks held by a latched fault
    fault: str | None = None  # the latched fault's reason (the first since the last reset), if any
    events: list[SafetyEvent] = field(default_factory=list)
    max_events: int = 1000  # events kept (the oldest are dropped); counters keep counting

    def add_event(self, event: SafetyEvent) -> None:
        self.events.append(event)
        if len(self.events) > self.max_events:
            del self.events[: len(self.events) - self.max_events]


def _age_too_old(age_s: float, timeout_s: float) -> bool:
    return not (np.isfinite(age_s) and age_s <= timeout_s)


def _elapsed(now: float, then: float | None, cap: float) -> float:
    """``now - then`` clipped to ``[0, cap]``; 0 when either is not a finite time (a broken clock
    earns no motion)."""
    if then is None:
        return cap
    try:
        dt = float(now) - float(then)
    except (TypeError, ValueError):
        return 0.0
    return float(np.clip(dt, 0.0, cap)) if np.isfinite(dt) else 0.0


class SafetyLayer:
    """Clamps, speed-limits, checks the sensors and watches the commands for one robot (see the
    module docstring). ``clock``: seconds, monotonic; :meth:`step` uses it unless given ``now``."""

    def __init__(
        self,
        description: RobotDescription,
        config: SafetyConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.description = description
        self.config = config or SafetyConfig()
        self.clock = clock
        self.low = np.asarray(description.joint_low, dtype=np.float32)
        self.high = np.asarray(description.joint_high, dtype=np.float32)
        self.velocity = np.asarray(description.max_velocity, dtype=np.float64)
        self.period = 1.0 / float(description.control_hz)
        self.max_delta = np.asarray(description.max_delta, dtype=np.float32)  # the largest step of a tick
        span = np.asarray(description.joint_high, np.float64) - np.asarray(description.joint_low, np.float64)
        self._margin = (self.config.measurement_margin * span).astype(np.float32)
        self._tracked = np.array(["gripper" not in n for n in description.joint_names])
        self.stats = SafetyStats()
        self.reset()

    def reset(self) -> None:
        """Forget the previous command, the readings and a latched fault (a new episode: the next
        command starts from a freshly proven measurement)."""
        self._previous: np.ndarray | None = None
        self._t_previous: float | None = None
        self._tripped: str | None = None
        self._fault: str | None = None
        self._settle: list[np.ndarray] = []  # successive agreeing readings before the first command
        self._reading: np.ndarray | None = None  # the last reading that passed the checks
        self._t_reading: float | None = None
        self._off_since: float | None = None  # since when the arm has not followed (or read unusably)
        self._followed: np.ndarray | None = None  # the last plausible reading after the start

    @property
    def tripped(self) -> str | None:
        """The watchdog's reason while it holds, else None."""
        return self._tripped

    @property
    def fault(self) -> str | None:
        """The latched fault's reason (until :meth:`reset`), else None."""
        return self._fault

    @property
    def previous(self) -> np.ndarray | None:
        """The last command returned (A,), or None before the first (or after :meth:`reset`)."""
        return None if self._previous is None else self._previous.copy()

    def resume_from(self, command: object, now: float | None = None) -> bool:
        """Take ``command`` (A,) as the last command sent at ``now`` (a driver that sent it itself, e.g.
        after homing), so that the next step is speed-limited against it. Refused (False, nothing
        changes) unless it is a finite vector inside the limits."""
        q, _ = self._as_vector(command)
        if q is None or outside_distance(q, self.low, self.high).max() > 0:
            return False
        self._previous, self._t_previous = q.copy(), self.clock() if now is None else now
        self._reading, self._t_reading = q.copy(), self._t_previous
        return True

    def _watchdog(
        self, tick: int, observation_age_s: float, action_age_s: float, has_chunk: bool
    ) -> str | None:
        c = self.config
        reason = None
        if _age_too_old(observation_age_s, c.observation_timeout_s):
            reason = f"no fresh observation for {observation_age_s:.3f} s (> {c.observation_timeout_s} s)"
        elif has_chunk and _age_too_old(action_age_s, c.action_timeout_s):
            reason = f"no new action chunk for {action_age_s:.3f} s (> {c.action_timeout_s} s)"
        elif not has_chunk and _age_too_old(action_age_s, c.startup_timeout_s):
            reason = f"no action chunk {action_age_s:.1f} s after start (> {c.startup_timeout_s} s)"
        if reason and not self._tripped:
            self.stats.watchdog_trips += 1
            self.stats.add_event(SafetyEvent(tick, "watchdog_trip", reason))
        elif not reason and self._tripped:
            self.stats.add_event(SafetyEvent(tick, "watchdog_clear", f"recovered from: {self._tripped}"))
        self._tripped = reason
        return reason

    def _as_vector(self, x: object) -> tuple[np.ndarray | None, str | None]:
        """(A,) float32 of ``x``, or None and why not (wrong shape, not numeric, not finite)."""
        try:
            with np.errstate(over="ignore"):
                a = np.asarray(x, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            return None, f"not a numeric vector ({exc})"
        if a.shape != self.low.shape:
            return None, f"shape {a.shape}, the robot takes {self.low.shape}"
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            return None, f"non-finite values at joints {self._names(bad)}"
        return a, None

    def _names(self, idx: np.ndarray) -> str:
        names = [self.description.joint_names[i] for i in idx[:4]]
        return f"{names}{' ...' if idx.size > 4 else ''}"

    def _sensor_fault(self, tick: int, why: str) -> None:
        self.stats.sensor_faults += 1
        self.stats.add_event(SafetyEvent(tick, "bad_measurement", f"joint reading refused: {why}"))

    def _judge(self, tick: int, qpos: object, now: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(reading, base)``: the reading as (A,) float32 if it is plausible (finite, inside the limits
        with the margin, and no faster a change from the last plausible reading than the joints can
        move), else None, reported as a sensor fault naming the joints; ``base`` is the reading the
        next one is compared with (a reading that jumped is one, as which of the two is wrong is
        unknown), or None."""
        q, why = self._as_vector(qpos)
        if q is None:
            self._sensor_fault(tick, why or "unusable")
            return None, None
        far = np.flatnonzero(outside_distance(q, self.low, self.high) > self._margin)
        if far.size:
            j = int(far[0])
            self._sensor_fault(
                tick,
                f"joints {self._names(far)} read outside their limits (e.g. {q[j]:.3f} against "
                f"[{self.low[j]:.3f}, {self.high[j]:.3f}]): a sensor fault",
            )
            return None, None
        if self._reading is not None:
            dt = _elapsed(now, self._t_reading, cap=np.inf)
            bound = self.velocity * (dt + self.period)
            jump = np.abs(q.astype(np.float64) - self._reading) > bound
            if jump.any():
                j = int(np.flatnonzero(jump)[0])
                self._sensor_fault(
                    tick,
                    f"joints {self._names(np.flatnonzero(jump))} jumped faster than they can move (e.g. "
                    f"{abs(float(q[j]) - float(self._reading[j])):.3f} in {dt:.3f} s at most "
                    f"{self.velocity[j]:g}/s): a sensor fault",
                )
                self._reading, self._t_reading = q, now
                return None, q
        self._reading, self._t_reading = q, now
        return q, q

    def _start(self, tick: int, qpos: object, now: float) -> np.ndarray | None:
        """Before the first command: the proven start position (invariant 4), or None."""
        if qpos is None:
            return None
        q, base = self._judge(tick, qpos, now)
        if q is None:
            self._settle = [] if base is None else [base]  # a jump: the newer reading may be the true one
            return None
        self._settle.append(q)
        if len(self._settle) < self.config.settle_readings:
            return None
        window = np.stack(self._settle[-self.config.settle_readings :])
        return np.median(window, axis=0).astype(np.float32)

    def _follow(self, tick: int, qpos: object, now: float) -> None:
        """After the first command: compare the reading with the last command (invariant 5); latch a
        fault when the arm has not followed, or the readings were unusable, for too long."""
        if qpos is None or self._fault is not None:
            return
        q, _ = self._judge(tick, qpos, now)
        off = None
        if q is None:
            off = "the joint readings are unusable"
        else:
            self._followed = q
            err = np.abs(q.astype(np.float64) - self._previous) * self._tracked
            bad = np.flatnonzero(err > self.config.tracking_tolerance)
            if bad.size:
                off = (
                    f"joints {self._names(bad)} do not follow the command (up to {err.max():.3f} off, "
                    f"tolerance {self.config.tracking_tolerance:g}): a collision, a dead motor or the "
                    "wrong robot"
                )
        if off is None:
            self._off_since = None
            return
        if self._off_since is None:
            self._off_since = now
        held_for = _elapsed(now, self._off_since, cap=np.inf)
        if held_for >= self.config.tracking_timeout_s:
            self._fault = f"{off} for {held_for:.2f} s: holding until reset"
            self.stats.fault = self.stats.fault or self._fault
            self.stats.add_event(SafetyEvent(tick, "fault", self._fault))

    def _no_further(self, command: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Where a tracked joint already leads the arm by more than ``tracking_tolerance``, its command
        may move back towards the arm but not further from it (so a stuck arm is never commanded
        further away while its fault builds up). Only ever between ``reference`` and ``command``."""
        if self._followed is None or self._previous is None:
            return command
        arm = self._followed.astype(np.float64)
        lead = np.abs(reference.astype(np.float64) - arm)
        over = self._tracked & (lead > self.config.tracking_tolerance)
        if not over.any():
            return command
        clipped = np.clip(command.astype(np.float64), arm - lead, arm + lead).astype(command.dtype)
        return np.where(over, np.where(np.abs(clipped - arm) <= lead, clipped, reference), command)

    def step(
        self,
        tick: int,
        proposed: np.ndarray | None,
        qpos: np.ndarray | None,
        *,
        observation_age_s: float = 0.0,
        action_age_s: float = 0.0,
        has_chunk: bool = True,
        now: float | None = None,
    ) -> SafeCommand:
        """The command for ``tick`` from ``proposed`` (A,) or None (hold). ``qpos`` (A,) is the newest
        joint reading, or None when there is no new one; ``now`` the time on the layer's clock (default:
        read it). Never raises on its inputs."""
        if now is None:
            now = self.clock()
        held = self._watchdog(tick, observation_age_s, action_age_s, has_chunk)
        kind: CommandKind = "watchdog" if held is not None else "action"
        if held is not None:
            self.stats.watchdog_ticks += 1
        action = None
        if proposed is not None and held is None:
            action, why = self._as_vector(proposed)
            if action is None:
                held, kind = f"action rejected: {why}", "rejected"
                self.stats.rejected_actions += 1
                self.stats.add_event(SafetyEvent(tick, "rejected_action", held))
        elif proposed is None and held is None:
            held, kind = "hold", "hold"
        if self._previous is None:
            reference = self._start(tick, qpos, now)
            if reference is None:
                self.stats.unknown_position_ticks += 1
                return SafeCommand(None, "position unknown: no proven measurement yet", kind="none")
            dt = self.period
        else:
            reference = self._previous
            self._follow(tick, qpos, now)
            dt = _elapsed(now, self._t_previous, cap=self.period)
            if self._fault is not None:
                self.stats.fault_ticks += 1
                held, kind, action = self._fault, "fault", None
        max_step = (self.velocity * dt).astype(np.float32)
        target = reference if action is None else action
        command, n_clamped = clamp_to_limits(target, self.low, self.high)
        command, n_limited = limit_rate(command, reference, max_step)
        command = self._no_further(command, reference).astype(np.float32)
        if action is not None:
            self.stats.clamped_ticks += n_clamped > 0
            self.stats.rate_limited_ticks += n_limited > 0
        self._previous, self._t_previous = command, now
        return SafeCommand(command.copy(), held, n_clamped, n_limited, kind, reference.copy(), max_step)
