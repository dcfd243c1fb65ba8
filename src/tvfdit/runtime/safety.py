"""Safety layer between the policy and the robot: joint limits, change per tick, watchdog (numpy only).

Every limit comes from the :class:`~tvfdit.runtime.robot.RobotDescription`. Per tick,
:meth:`SafetyLayer.step` turns the proposed action (or None: hold) into the command that is sent:

1. watchdog: if no fresh observation for ``observation_timeout_s``, or no new chunk for
   ``action_timeout_s`` (``startup_timeout_s`` before the first one), hold position (repeat the last
   command) and report it; it clears by itself when both come back;
2. a non-finite action is replaced by a hold and reported;
3. clamp to the joint limits;
4. limit the change from the previous command to ``max_delta`` per joint.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tvfdit.runtime.robot import RobotDescription


def clamp_to_limits(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, int]:
    """Clip (A,) to ``[low, high]``; returns the clipped action and how many joints were clipped."""
    out = np.clip(action, low, high)
    return out, int(np.count_nonzero(out != action))


def limit_rate(action: np.ndarray, previous: np.ndarray, max_delta: np.ndarray) -> tuple[np.ndarray, int]:
    """Limit ``|action - previous|`` to ``max_delta`` per joint (A,); returns it and #joints limited."""
    over = np.abs(action - previous) > max_delta  # only these change (no float round-off elsewhere)
    out = np.where(over, previous + np.clip(action - previous, -max_delta, max_delta), action)
    return out, int(np.count_nonzero(over))


@dataclass(frozen=True)
class SafetyConfig:
    """Watchdog timeouts in seconds; ``clamp`` / ``rate_limit`` switch those stages (on by default)."""

    observation_timeout_s: float = 0.2
    action_timeout_s: float = 0.5
    startup_timeout_s: float = 30.0
    clamp: bool = True
    rate_limit: bool = True

    def __post_init__(self) -> None:
        for name in ("observation_timeout_s", "action_timeout_s", "startup_timeout_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SafetyConfig.{name}={value!r} must be a positive number of seconds")


@dataclass(frozen=True)
class SafetyEvent:
    """A watchdog trip or clear, or a rejected action, at control tick ``tick``."""

    tick: int
    kind: str  # "watchdog_trip" | "watchdog_clear" | "nonfinite_action"
    reason: str


@dataclass(frozen=True)
class SafeCommand:
    """The command to send (A,) float32, or None when there is nothing to hold yet (send nothing)."""

    command: np.ndarray | None
    held: str | None = None  # why the position was held, None if the action went through
    clamped: int = 0  # joints clipped to a limit
    rate_limited: int = 0  # joints slowed down


@dataclass
class SafetyStats:
    clamped_ticks: int = 0
    rate_limited_ticks: int = 0
    watchdog_trips: int = 0
    watchdog_ticks: int = 0  # ticks spent holding because of the watchdog
    nonfinite_actions: int = 0
    events: list[SafetyEvent] = field(default_factory=list)


class SafetyLayer:
    """Clamps, rate-limits and watches the commands for one robot (see the module docstring)."""

    def __init__(self, description: RobotDescription, config: SafetyConfig | None = None) -> None:
        self.description = description
        self.config = config or SafetyConfig()
        self.low = np.asarray(description.joint_low, dtype=np.float32)
        self.high = np.asarray(description.joint_high, dtype=np.float32)
        self.max_delta = np.asarray(description.max_delta, dtype=np.float32)
        self.stats = SafetyStats()
        self._previous: np.ndarray | None = None
        self._tripped: str | None = None

    def reset(self) -> None:
        self._previous, self._tripped = None, None

    @property
    def tripped(self) -> str | None:
        """The watchdog's reason while it holds, else None."""
        return self._tripped

    def _watchdog(
        self, tick: int, observation_age_s: float, action_age_s: float, has_chunk: bool
    ) -> str | None:
        c = self.config
        reason = None
        if observation_age_s > c.observation_timeout_s:
            reason = f"no fresh observation for {observation_age_s:.3f} s (> {c.observation_timeout_s} s)"
        elif has_chunk and action_age_s > c.action_timeout_s:
            reason = f"no new action chunk for {action_age_s:.3f} s (> {c.action_timeout_s} s)"
        elif not has_chunk and action_age_s > c.startup_timeout_s:
            reason = f"no action chunk {action_age_s:.1f} s after start (> {c.startup_timeout_s} s)"
        if reason and not self._tripped:
            self.stats.watchdog_trips += 1
            self.stats.events.append(SafetyEvent(tick, "watchdog_trip", reason))
        elif not reason and self._tripped:
            self.stats.events.append(SafetyEvent(tick, "watchdog_clear", f"recovered from: {self._tripped}"))
        self._tripped = reason
        return reason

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
        position, used as the previous command before the first one."""
        held = self._watchdog(tick, observation_age_s, action_age_s, has_chunk)
        if held is not None:
            self.stats.watchdog_ticks += 1
        if proposed is not None and held is None and not np.all(np.isfinite(proposed)):
            held = "non-finite action rejected"
            self.stats.nonfinite_actions += 1
            self.stats.events.append(SafetyEvent(tick, "nonfinite_action", f"action {proposed!r}"))
        previous = self._previous
        if previous is None and qpos is not None:
            previous = np.asarray(qpos, dtype=np.float32)
        if held is not None or proposed is None:
            if previous is None:
                return SafeCommand(None, held or "nothing to hold yet")
            command = np.clip(previous, self.low, self.high) if self.config.clamp else previous.copy()
            self._previous = command
            return SafeCommand(command.copy(), held or "hold")
        action = np.asarray(proposed, dtype=np.float32)
        if action.shape != self.low.shape:
            raise ValueError(f"action has shape {action.shape}, the robot takes {self.low.shape}")
        n_clamped = n_limited = 0
        if self.config.clamp:
            action, n_clamped = clamp_to_limits(action, self.low, self.high)
        if self.config.rate_limit and previous is not None:
            action, n_limited = limit_rate(action, previous, self.max_delta)
        self.stats.clamped_ticks += n_clamped > 0
        self.stats.rate_limited_ticks += n_limited > 0
        self._previous = action
        return SafeCommand(action.copy(), None, n_clamped, n_limited)
