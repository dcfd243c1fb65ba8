"""Closed-loop rollouts in simulation through the runtime's own pieces.

A rollout uses what runs on the robot: :class:`~tvfdit.runtime.spec.FrameHistory` builds the T-frame
stack, ``infer`` is the runtime's model adapter (:class:`~tvfdit.runtime.policy_io.PolicyInference`
around the :class:`~tvfdit.models.inference.InferenceEngine`, or a policy-server client), and
:class:`~tvfdit.runtime.ensemble.ChunkBuffer` does the temporal ensembling and skips stale actions,
and the safety layer's clamp to the joint limits and limit on the change per tick (from the sim's
robot description) shape every command.
Time is simulated, not wall-clock: a chunk is requested every ``query_every`` ticks and becomes usable
``latency_ticks`` later, so an evaluation is reproducible whatever the machine's load. With
``ensemble.mode="rtc"`` a request carries the newest arrived chunk's remaining actions and the delay
the buffer measured, as in the runtime.

Each episode also reports the smoothness of what was commanded (:mod:`tvfdit.eval.metrics`): the
largest jump at a chunk switch and the mean jerk.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.eval.metrics import mean_jerk, seam_jump
from tvfdit.runtime.ensemble import ChunkBuffer, EnsembleConfig
from tvfdit.runtime.safety import clamp_to_limits, limit_rate
from tvfdit.runtime.spec import FrameHistory, PolicySpec

InferFn = Callable[[dict[str, Any]], np.ndarray]


@dataclass(frozen=True)
class Disturbance:
    """At ``step``, move object ``name`` (None: the task's first object) by ``offset`` (dx, dy, dz)
    metres and turn it by ``rotate_deg`` degrees: in the grip of the hand holding it, or about the
    vertical if no hand does (:meth:`tvfdit.sim.aloha.AlohaSim.rotate_object`; the paper's Fig. 6
    turns the tube the left hand holds)."""

    step: int
    offset: tuple[float, float, float] = (0.05, 0.05, 0.0)
    name: str | None = None
    rotate_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.step < 0:
            raise ConfigError(f"Disturbance.step={self.step} must be >= 0")
        if not np.isfinite(self.rotate_deg) or not np.all(np.isfinite(self.offset)):
            raise ConfigError(
                f"Disturbance: offset {self.offset} and rotate_deg {self.rotate_deg} must be finite"
            )

    def describe(self) -> str:
        parts = []
        if any(self.offset):
            parts.append(f"moved by {tuple(self.offset)} m")
        if self.rotate_deg:
            parts.append(f"turned by {self.rotate_deg:g} degrees")
        return f"{self.name or 'the first object'} {' and '.join(parts) or 'left alone'} at step {self.step}"


@dataclass(frozen=True)
class RolloutConfig:
    """``query_every``: ticks between chunk requests; ``latency_ticks``: ticks until a chunk is usable
    (0: the chunk acts at the tick of its observation); ``max_steps``: None = the task's episode length."""

    prompt: str
    query_every: int = 1
    latency_ticks: int = 0
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    max_steps: int | None = None
    stop_on_success: bool = True
    disturbance: Disturbance | None = None
    video_camera: str | None = None  # None: all cameras side by side

    def __post_init__(self) -> None:
        if self.query_every < 1:
            raise ConfigError(f"RolloutConfig.query_every={self.query_every} must be >= 1 tick")
        if self.latency_ticks < 0:
            raise ConfigError(f"RolloutConfig.latency_ticks={self.latency_ticks} must be >= 0")
        if self.ensemble.mode == "rtc" and self.query_every < self.latency_ticks:
            raise ConfigError(
                f"RolloutConfig: ensemble 'rtc' with query_every={self.query_every} < latency_ticks="
                f"{self.latency_ticks} keeps several requests in flight, each guided towards a chunk that "
                "the ones before it replace (the runtime runs one request at a time); use query_every >= "
                "latency_ticks"
            )


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    max_reward: int
    steps: int
    holds: int
    limited: int  # ticks whose command the safety limits changed (clamped, rate-limited or both)
    clamped: int  # ticks with a joint clipped to its limit (e.g. a gripper predicted below 0: harmless)
    rate_limited: int  # ticks with a joint slowed to its largest change per tick
    seam_jump: float  # largest change of a commanded joint at a chunk switch (rad or m per tick)
    jerk: float  # mean |third difference| of the commanded joints (per tick^3)
    qpos: np.ndarray  # (T, 14)
    actions: np.ndarray  # (T, 14)
    ee: dict[str, np.ndarray]  # arm -> (T, 3)
    frames: list[np.ndarray] | None  # video frames (H, W', 3), when recorded
    prompt: str = ""
    stage: str = ""  # the name of the top stage reached
    failure: str | None = None  # why it failed: a task-specific cause, or the stage it stopped before
    metrics: dict[str, float] = field(default_factory=dict)  # the task's own figures (a lab task's)

    def summary(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "prompt": self.prompt,
            "success": self.success,
            "max_reward": self.max_reward,
            "stage": self.stage,
            "failure": self.failure,
            "metrics": self.metrics,
            "steps": self.steps,
            "holds": self.holds,
            "safety_limited_ticks": self.limited,
            "clamped_ticks": self.clamped,
            "rate_limited_ticks": self.rate_limited,
            "seam_jump": self.seam_jump,
            "jerk": self.jerk,
        }


def _video_frame(images: dict[str, np.ndarray], camera: str | None) -> np.ndarray:
    if camera is not None:
        return images[camera]
    return np.concatenate([images[c] for c in images], axis=1)  # (H, C*W, 3)


class _DelayedChunks:
    """Chunks requested at tick k become usable at ``k + latency_ticks``; then the buffer ensembles them."""

    def __init__(self, buffer: ChunkBuffer, latency_ticks: int) -> None:
        self.buffer, self.latency_ticks = buffer, latency_ticks
        self.pending: list[tuple[int, int, np.ndarray]] = []  # (usable at tick, stamp, chunk)

    def request(self, tick: int, chunk: np.ndarray) -> None:
        self.pending.append((tick + self.latency_ticks, tick, chunk))

    def deliver(self, tick: int) -> None:
        """Hand the chunks usable at ``tick`` to the buffer."""
        for item in [p for p in self.pending if p[0] <= tick]:
            self.buffer.add(item[1], item[2])
            self.pending.remove(item)

    def action(self, tick: int) -> Any:
        """The buffer's action for ``tick`` (None: nothing covers it) once the chunks due are in."""
        self.deliver(tick)
        return self.buffer.action(tick)


@dataclass(frozen=True)
class _Limits:
    """The robot description's joint limits and largest change per tick, applied as the safety layer does."""

    low: np.ndarray
    high: np.ndarray
    max_delta: np.ndarray

    @classmethod
    def of(cls, description: Any) -> _Limits:
        as32 = lambda v: np.asarray(v, dtype=np.float32)  # noqa: E731
        return cls(as32(description.joint_low), as32(description.joint_high), as32(description.max_delta))

    def apply(self, action: Any, previous: np.ndarray) -> tuple[np.ndarray, int, int]:
        """``action`` clamped to the limits and rate-limited from ``previous``; the joints each changed."""
        action, n_clamped = clamp_to_limits(np.asarray(action, dtype=np.float32), self.low, self.high)
        action, n_limited = limit_rate(action, previous, self.max_delta)
        return action, n_clamped, n_limited


@dataclass
class _Trace:
    """What a rollout records tick by tick; :meth:`result` makes the :class:`EpisodeResult`."""

    qpos: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    ee: dict[str, list[np.ndarray]] = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list)
    stamps: list[int] = field(default_factory=list)  # the newest chunk behind each tick (-1: a hold)
    holds: int = 0
    limited: int = 0
    clamped: int = 0
    rate_limited: int = 0

    def add(
        self, sim: Any, qpos: np.ndarray, action: np.ndarray, stamp: int, n_clamped: int, n_limited: int
    ) -> None:
        self.stamps.append(stamp)
        self.limited += int(n_clamped + n_limited > 0)
        self.clamped += int(n_clamped > 0)
        self.rate_limited += int(n_limited > 0)
        self.qpos.append(qpos)
        self.actions.append(action)
        for arm, pos in sim.end_effector_positions().items():
            self.ee.setdefault(arm, []).append(pos)

    def result(self, sim: Any, seed: int, video: bool, prompt: str) -> EpisodeResult:
        actions = np.stack(self.actions)
        return EpisodeResult(
            seed=seed,
            success=bool(sim.success),
            max_reward=int(sim.max_reward),
            steps=len(self.actions),
            holds=self.holds,
            limited=self.limited,
            clamped=self.clamped,
            rate_limited=self.rate_limited,
            seam_jump=seam_jump(actions, np.asarray(self.stamps)),
            jerk=mean_jerk(actions),
            qpos=np.stack(self.qpos),
            actions=actions,
            ee={arm: np.stack(v) for arm, v in self.ee.items()},
            frames=self.frames if video else None,
            prompt=prompt,
            stage=sim.spec.stage_name(int(sim.max_reward)),
            failure=sim.failure_cause(),
            metrics=sim.task_metrics(),
        )


def _disturb(sim: Any, d: Disturbance) -> None:
    name = d.name or sim.object_names[0]
    if any(d.offset):
        pose = sim.object_pose(name)
        pose[:3] += np.asarray(d.offset)
        sim.set_object_pose(name, pose)
    if d.rotate_deg:
        sim.rotate_object(name, d.rotate_deg)


def _model_input(
    history: FrameHistory, obs: dict[str, Any], spec: PolicySpec, prompt: str, tick: int
) -> dict:
    model_input = {"images": history.stack(history.snapshot()), "prompt": prompt, "tick": tick}
    if spec.state_dim > 0:  # as the runtime does: the state token reads the measured joints
        model_input["state"] = np.asarray(obs["qpos"][: spec.state_dim], dtype=np.float32)
    return model_input


def _with_prefix(model_input: dict, buffer: ChunkBuffer, tick: int) -> dict:
    """``model_input`` with the newest chunk's remaining actions and the measured delay (``rtc``)."""
    prefix = buffer.prefix(tick)
    if prefix is not None:
        model_input["previous_actions"], model_input["delay"] = prefix
    return model_input


def rollout(
    sim: Any, infer: InferFn, spec: PolicySpec, config: RolloutConfig, seed: int, video: bool = False
) -> EpisodeResult:
    """One episode of ``sim`` (an :class:`~tvfdit.sim.AlohaSim`) from ``seed`` under the policy ``infer``."""
    sim.reset(seed)
    history = FrameHistory(spec)
    chunks = _DelayedChunks(
        ChunkBuffer(spec.chunk_size, spec.action_dim, config.ensemble), config.latency_ticks
    )
    limits = _Limits.of(sim.description)
    trace = _Trace()
    last = None
    for k in range(config.max_steps or sim.config.episode_len):
        if config.disturbance is not None and k == config.disturbance.step:
            _disturb(sim, config.disturbance)
        obs = sim.observe()
        history.push(obs["images"])
        if video:
            trace.frames.append(_video_frame(obs["images"], config.video_camera))
        if k % config.query_every == 0:
            chunks.deliver(k)  # a chunk that arrives at k is there for a request made at k
            model_input = _model_input(history, obs, spec, config.prompt, k)
            if config.ensemble.mode == "rtc":
                model_input = _with_prefix(model_input, chunks.buffer, k)
            chunks.request(k, infer(model_input))
        got = chunks.action(k)
        previous = last if last is not None else obs["qpos"]
        if got is None:  # nothing covers tick k: hold the last command (or where the robot is)
            trace.holds += 1
        action, n_clamped, n_limited = limits.apply(previous if got is None else got.action, previous)
        sim.act(action)
        last = np.asarray(action, dtype=np.float32)
        stamp = -1 if got is None else max(got.stamps)
        trace.add(sim, obs["qpos"], last, stamp, n_clamped, n_limited)
        if config.stop_on_success and sim.success:
            break
    return trace.result(sim, seed, video, config.prompt)
