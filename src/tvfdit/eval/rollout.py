"""Closed-loop rollouts in simulation through the runtime's own pieces.

A rollout uses what runs on the robot: :class:`~tvfdit.runtime.spec.FrameHistory` builds the T-frame
stack, ``infer`` is the runtime's model adapter (:class:`~tvfdit.runtime.policy_io.PolicyInference`
around the :class:`~tvfdit.models.inference.InferenceEngine`, or a policy-server client), and
:class:`~tvfdit.runtime.ensemble.ChunkBuffer` does the temporal ensembling and skips stale actions,
and the safety layer's clamp to the joint limits and limit on the change per tick (from the sim's
robot description) shape every command.
Time is simulated, not wall-clock: a chunk is requested every ``query_every`` ticks and becomes usable
``latency_ticks`` later, so an evaluation is reproducible whatever the machine's load.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.runtime.ensemble import ChunkBuffer, EnsembleConfig
from tvfdit.runtime.safety import clamp_to_limits, limit_rate
from tvfdit.runtime.spec import FrameHistory, PolicySpec

InferFn = Callable[[dict[str, Any]], np.ndarray]


@dataclass(frozen=True)
class Disturbance:
    """Move object ``name`` (None: the task's first object) by ``offset`` (dx, dy, dz) metres at ``step``."""

    step: int
    offset: tuple[float, float, float] = (0.05, 0.05, 0.0)
    name: str | None = None

    def __post_init__(self) -> None:
        if self.step < 0:
            raise ConfigError(f"Disturbance.step={self.step} must be >= 0")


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
    qpos: np.ndarray  # (T, 14)
    actions: np.ndarray  # (T, 14)
    ee: dict[str, np.ndarray]  # arm -> (T, 3)
    frames: list[np.ndarray] | None  # video frames (H, W', 3), when recorded

    def summary(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "success": self.success,
            "max_reward": self.max_reward,
            "steps": self.steps,
            "holds": self.holds,
            "safety_limited_ticks": self.limited,
            "clamped_ticks": self.clamped,
            "rate_limited_ticks": self.rate_limited,
        }


def _video_frame(images: dict[str, np.ndarray], camera: str | None) -> np.ndarray:
    if camera is not None:
        return images[camera]
    return np.concatenate([images[c] for c in images], axis=1)  # (H, C*W, 3)


def rollout(
    sim: Any, infer: InferFn, spec: PolicySpec, config: RolloutConfig, seed: int, video: bool = False
) -> EpisodeResult:
    """One episode of ``sim`` (an :class:`~tvfdit.sim.AlohaSim`) from ``seed`` under the policy ``infer``."""
    sim.reset(seed)
    history = FrameHistory(spec)
    buffer = ChunkBuffer(spec.chunk_size, spec.action_dim, config.ensemble)
    pending: list[tuple[int, int, np.ndarray]] = []  # (usable at tick, stamp, chunk)
    steps = config.max_steps or sim.config.episode_len
    qpos, actions, frames = [], [], []
    ee: dict[str, list[np.ndarray]] = {}
    holds = limited = clamped = rate_limited = 0
    last = None
    low = np.asarray(sim.description.joint_low, dtype=np.float32)
    high = np.asarray(sim.description.joint_high, dtype=np.float32)
    max_delta = np.asarray(sim.description.max_delta, dtype=np.float32)
    for k in range(steps):
        d = config.disturbance
        if d is not None and k == d.step:
            name = d.name or sim.object_names[0]
            pose = sim.object_pose(name)
            pose[:3] += np.asarray(d.offset)
            sim.set_object_pose(name, pose)
        obs = sim.observe()
        history.push(obs["images"])
        if video:
            frames.append(_video_frame(obs["images"], config.video_camera))
        if k % config.query_every == 0:
            model_input = {"images": history.stack(history.snapshot()), "prompt": config.prompt, "tick": k}
            if spec.state_dim > 0:  # as the runtime does: the state token reads the measured joints
                model_input["state"] = np.asarray(obs["qpos"][: spec.state_dim], dtype=np.float32)
            pending.append((k + config.latency_ticks, k, infer(model_input)))
        for item in [p for p in pending if p[0] <= k]:
            buffer.add(item[1], item[2])
            pending.remove(item)
        got = buffer.action(k)
        if got is None:  # nothing covers tick k: hold the last command (or where the robot is)
            holds += 1
            action = last if last is not None else obs["qpos"]
        else:
            action = got.action
        action, n_clamped = clamp_to_limits(np.asarray(action, dtype=np.float32), low, high)
        action, n_limited = limit_rate(action, last if last is not None else obs["qpos"], max_delta)
        limited += int(n_clamped + n_limited > 0)
        clamped += int(n_clamped > 0)
        rate_limited += int(n_limited > 0)
        sim.act(action)
        last = np.asarray(action, dtype=np.float32)
        qpos.append(obs["qpos"])
        actions.append(last)
        for arm, pos in sim.end_effector_positions().items():
            ee.setdefault(arm, []).append(pos)
        if config.stop_on_success and sim.success:
            break
    return EpisodeResult(
        seed=seed,
        success=bool(sim.success),
        max_reward=int(sim.max_reward),
        steps=len(actions),
        holds=holds,
        limited=limited,
        clamped=clamped,
        rate_limited=rate_limited,
        qpos=np.stack(qpos),
        actions=np.stack(actions),
        ee={arm: np.stack(v) for arm, v in ee.items()},
        frames=frames if video else None,
    )
