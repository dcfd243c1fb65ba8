"""Safety layer between the policy and the robot: joint limits, change per tick, watchdog (numpy only).

Every limit comes from the :class:`~tvfdit.runtime.robot.RobotDescription`. Per tick,
:meth:`SafetyLayer.step` turns the proposed action (or None: hold) into the command that is sent.
Whatever it is given (NaN or inf anywhere, a wrong shape, a robot outside its limits, no measurement
at all), every command it returns satisfies three invariants, checked by a fault-injection test:

1. *finite*: every value is a finite float32;
2. *within limits*: every joint is within ``[joint_low, joint_high]``, or, for a joint that started
   outside them, strictly closer to them than the previous command by ``max_delta`` (or inside);
3. *rate-limited*: ``|command - reference| <= max_delta`` per joint, exactly in float32, where the
   reference is the previous command sent, or, for the first command, the measured position.

The stages of a tick:

1. watchdog: if no fresh observation for ``observation_timeout_s``, or no new chunk for
   ``action_timeout_s`` (``startup_timeout_s`` before the first one), hold position and report it; it
   clears by itself when both come back (an age that is not a finite number counts as too old);
2. an action that is not a finite (A,) vector is rejected: the tick holds and the reason is reported;
3. the reference: the previous command sent; before the first one, the measured ``qpos`` if it is
   finite, of the right shape and no further than ``measurement_margin`` of a joint's range outside
   its limits. Without a reference nothing is sent (the robot is where nobody knows);
4. the target (the action, or the reference when holding) is clipped to the joint limits and its
   change from the reference limited to ``max_delta``: a robot that starts outside its limits, or an
   action far away, ramps at the rate limit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.runtime.robot import RobotDescription

CommandKind = Literal["action", "hold", "watchdog", "rejected", "none"]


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
    """Watchdog timeouts in seconds. ``measurement_margin``: the share of a joint's range by which a
    measured start position may lie outside the joint's limits and still be ramped back from; a
    reading further out is taken as a sensor fault and nothing is sent until a plausible one comes."""

    observation_timeout_s: float = 0.2
    action_timeout_s: float = 0.5
    startup_timeout_s: float = 30.0
    measurement_margin: float = 0.5

    def __post_init__(self) -> None:
        for name in ("observation_timeout_s", "action_timeout_s", "startup_timeout_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"SafetyConfig.{name}={value!r} must be a positive number of seconds")
        if not (np.isfinite(self.measurement_margin) and self.measurement_margin >= 0):
            raise ConfigError(
                f"SafetyConfig.measurement_margin={self.measurement_margin!r} must be a share >= 0 of "
                "each joint's range (0.5 trusts readings up to half the range outside the limits)"
            )


@dataclass(frozen=True)
class SafetyEvent:
    """A watchdog trip or clear, a rejected action or an unusable measurement, at control tick ``tick``."""

    tick: int
    kind: str  # "watchdog_trip" | "watchdog_clear" | "rejected_action" | "bad_measurement"
    reason: str


@dataclass(frozen=True)
class SafeCommand:
    """The command to send (A,) float32, or None when the robot's position is unknown (send nothing).

    ``kind``: ``"action"`` (the proposed action went through, maybe clamped and slowed), ``"hold"``
    (nothing proposed: the reference is held), ``"watchdog"`` (the watchdog holds), ``"rejected"`` (a
    bad action was replaced by a hold) or ``"none"`` (nothing sent). ``reference`` (A,) is what the
    rate limit was applied against: the previous command, or the measured position for the first.
    """

    command: np.ndarray | None
    held: str | None = None  # why the position was held, None if the action went through
    clamped: int = 0  # joints clipped to a limit
    rate_limited: int = 0  # joints slowed down
    kind: CommandKind = "action"
    reference: np.ndarray | None = None


@dataclass
class SafetyStats:
    clamped_ticks: int = 0
    rate_limited_ticks: int = 0
    watchdog_trips: int = 0
    watchdog_ticks: int = 0  # ticks spent holding because of the watchdog
    rejected_actions: int = 0  # non-finite or wrong-shape actions replaced by a hold
    unknown_position_ticks: int = 0  # ticks with nothing sent: no usable measurement and no command yet
    events: list[SafetyEvent] = field(default_factory=list)
    max_events: int = 1000  # events kept (the oldest are dropped); counters keep counting

    def add_event(self, event: SafetyEvent) -> None:
        self.events.append(event)
        if len(self.events) > self.max_events:
            del self.events[: len(self.events) - self.max_events]


def _age_too_old(age_s: float, timeout_s: float) -> bool:
    return not (np.isfinite(age_s) and age_s <= timeout_s)


class SafetyLayer:
    """Clamps, rate-limits and watches the commands for one robot (see the module docstring)."""

    def __init__(self, description: RobotDescription, config: SafetyConfig | None = None) -> None:
        self.description = description
        self.config = config or SafetyConfig()
        self.low = np.asarray(description.joint_low, dtype=np.float32)
        self.high = np.asarray(description.joint_high, dtype=np.float32)
        self.max_delta = np.asarray(description.max_delta, dtype=np.float32)
        span = np.asarray(description.joint_high, np.float64) - np.asarray(description.joint_low, np.float64)
        self._margin = (self.config.measurement_margin * span).astype(np.float32)
        self.stats = SafetyStats()
        self._previous: np.ndarray | None = None
        self._tripped: str | None = None

    def reset(self) -> None:
        """Forget the previous command (a new episode: the next one starts from the measurement)."""
        self._previous, self._tripped = None, None

    @property
    def tripped(self) -> str | None:
        """The watchdog's reason while it holds, else None."""
        return self._tripped

    @property
    def previous(self) -> np.ndarray | None:
        """The last command returned (A,), or None before the first (or after :meth:`reset`)."""
        return None if self._previous is None else self._previous.copy()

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
            a = np.asarray(x, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            return None, f"not a numeric vector ({exc})"
        if a.shape != self.low.shape:
            return None, f"shape {a.shape}, the robot takes {self.low.shape}"
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            names = [self.description.joint_names[i] for i in bad[:4]]
            return None, f"non-finite values at joints {names}{' ...' if bad.size > 4 else ''}"
        return a, None

    def _reference(self, tick: int, qpos: object) -> np.ndarray | None:
        """The previous command, else a plausible measured position, else None (reported)."""
        if self._previous is not None:
            return self._previous
        if qpos is None:
            return None
        q, why = self._as_vector(qpos)
        if q is not None:
            far = np.flatnonzero(outside_distance(q, self.low, self.high) > self._margin)
            if far.size:
                names = [self.description.joint_names[i] for i in far[:4]]
                q, why = None, f"joints {names} read further outside their limits than the margin allows"
        if q is None:
            self.stats.add_event(SafetyEvent(tick, "bad_measurement", f"measured position unusable: {why}"))
        return q

    def step(
        self,
        tick: int,
        proposed: np.ndarray | None,
        qpos: np.ndarray | None,
        *,
        observation_age_s: float = 0.0,
        action_age_s: float = 0.0,
        has_chunk: bool = True,
    ) -> SafeCommand:
        """The command for ``tick`` from ``proposed`` (A,) or None (hold); ``qpos`` (A,) is the measured
        position, the reference before the first command. Never raises on its inputs."""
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
        reference = self._reference(tick, qpos)
        if reference is None:
            self.stats.unknown_position_ticks += 1
            return SafeCommand(None, "position unknown: no usable measurement yet", kind="none")
        target = reference if action is None else action
        command, n_clamped = clamp_to_limits(target, self.low, self.high)
        command, n_limited = limit_rate(command, reference, self.max_delta)
        command = command.astype(np.float32)
        if action is not None:
            self.stats.clamped_ticks += n_clamped > 0
            self.stats.rate_limited_ticks += n_limited > 0
        self._previous = command
        return SafeCommand(command.copy(), held, n_clamped, n_limited, kind, reference.copy())
