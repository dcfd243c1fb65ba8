"""The robot interface, the ALOHA description, a stand-in simulator and a replay robot (numpy only).

A robot is anything with a ``description`` and three methods (:class:`Robot`)::

    observe() -> {"images": {camera: uint8 (H, W, 3)}, "qpos": float32 (A,), "tick": int (optional)}
                 or None when nothing new is available (the watchdog counts that)
    act(action: float32 (A,)) -> None       # joint-position command; must not block
    reset(seed: int | None = None) -> None
    stop() -> None                          # the loop has ended (normally or on a fault): nothing
                                            # more will be commanded; a real arm holds or brakes

``tick`` (if present) identifies the capture; an observation whose tick equals the previous one is
not fresh. The MuJoCo ALOHA simulator (``tvfdit.sim``) implements the same protocol; until it is
there, :class:`KinematicSimRobot` is a *stand-in*: first-order joint dynamics and synthetic images,
no physics, no objects, nothing a policy could learn a task from. It exists to exercise the runtime.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tvfdit.config import ConfigError

# ViperX 300 6DOF joint ranges in rad (Interbotix / ALOHA MuJoCo models), per arm; gripper 0 closed .. 1 open.
_ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
_ARM_LOW = (-3.14158, -1.85005, -1.76278, -3.14158, -1.8675, -3.14158, 0.0)
_ARM_HIGH = (3.14158, 1.25664, 1.6057, 3.14158, 2.23402, 3.14158, 1.0)
# Speed limits per second: pi rad/s for the joints (about the no-load speed of the arm's servos),
# 5 /s for the normalised gripper (fully open to closed in 0.2 s).
_ARM_VELOCITY = (np.pi,) * 6 + (5.0,)
# ACT's start pose of the arm joints; gripper nearly closed.
_ARM_HOME = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.1)


@dataclass(frozen=True)
class RobotDescription:
    """Joint limits, speed limits, rate and cameras of a robot; the safety layer takes its limits here.

    ``max_velocity`` is per second; :attr:`max_delta` is the largest change per control tick.
    """

    name: str
    joint_names: tuple[str, ...]
    joint_low: tuple[float, ...]
    joint_high: tuple[float, ...]
    max_velocity: tuple[float, ...]
    home: tuple[float, ...]
    control_hz: float = 50.0
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    image_size: tuple[int, int] = (224, 224)

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for name in ("joint_low", "joint_high", "max_velocity", "home"):
            if len(getattr(self, name)) != n:
                raise ConfigError(
                    f"RobotDescription.{name} has {len(getattr(self, name))} values for {n} joints"
                )
        bad = [j for j, lo, hi in zip(self.joint_names, self.joint_low, self.joint_high) if not lo < hi]
        if bad:
            raise ConfigError(f"RobotDescription: joint_low must be < joint_high, not for {bad}")
        if any(not v > 0 for v in self.max_velocity):
            raise ConfigError(f"RobotDescription.max_velocity={self.max_velocity} must all be > 0")
        outside = [
            j
            for j, h, lo, hi in zip(self.joint_names, self.home, self.joint_low, self.joint_high)
            if not lo <= h <= hi
        ]
        if outside:
            raise ConfigError(f"RobotDescription.home is outside the joint limits for {outside}")
        if not self.control_hz > 0:
            raise ConfigError(f"RobotDescription.control_hz={self.control_hz} must be > 0")

    @property
    def action_dim(self) -> int:
        return len(self.joint_names)

    @property
    def max_delta(self) -> tuple[float, ...]:
        """Largest change per control tick: ``max_velocity / control_hz``."""
        return tuple(v / self.control_hz for v in self.max_velocity)


def aloha_description(
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist"),
    image_size: tuple[int, int] = (224, 224),
    control_hz: float = 50.0,
) -> RobotDescription:
    """Dual ViperX 300 (ALOHA): 14 joints, left arm first, grippers normalised 0..1."""
    return RobotDescription(
        name="aloha",
        joint_names=tuple(f"{side}_{j}" for side in ("left", "right") for j in _ARM_JOINTS),
        joint_low=_ARM_LOW * 2,
        joint_high=_ARM_HIGH * 2,
        max_velocity=_ARM_VELOCITY * 2,
        home=_ARM_HOME * 2,
        control_hz=control_hz,
        cameras=tuple(cameras),
        image_size=tuple(image_size),
    )


@runtime_checkable
class Robot(Protocol):
    description: RobotDescription

    def observe(self) -> dict[str, Any] | None: ...

    def act(self, action: np.ndarray) -> None: ...

    def reset(self, seed: int | None = None) -> None: ...

    def stop(self) -> None: ...


class KinematicSimRobot:
    """Stand-in simulator: ``qpos`` follows the command with time constant ``tau_s`` per ``act``.

    Each camera shows one bar per joint whose height is the joint's position in its range (the top
    camera all joints, a wrist camera its own arm), on a per-camera background. Simulated time
    advances by one control period per ``act``; nothing here is physical.
    """

    def __init__(self, description: RobotDescription | None = None, tau_s: float = 0.05) -> None:
        self.description = description or aloha_description()
        if not tau_s > 0:
            raise ValueError(f"KinematicSimRobot tau_s={tau_s} must be > 0 seconds")
        self._alpha = float(1.0 - np.exp(-1.0 / (self.description.control_hz * tau_s)))
        self._low = np.asarray(self.description.joint_low, dtype=np.float32)
        self._high = np.asarray(self.description.joint_high, dtype=np.float32)
        h, w = self.description.image_size
        self._backgrounds = {}
        for i, cam in enumerate(self.description.cameras):
            ramp = np.linspace(40, 90, h, dtype=np.float32)[:, None]
            bg = np.zeros((h, w, 3), dtype=np.uint8)
            bg[..., i % 3] = ramp.astype(np.uint8)
            self._backgrounds[cam] = bg
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        rng = np.random.default_rng(seed)
        home = np.asarray(self.description.home, dtype=np.float32)
        self.qpos = np.clip(
            home + rng.normal(0.0, 0.02, home.shape).astype(np.float32), self._low, self._high
        )
        self.tick = 0  # control periods simulated
        self._captures = 0  # observations taken: each is a new sample, as a real sensor's would be

    def _joints_for(self, cam: str) -> np.ndarray:
        n = self.description.action_dim
        if cam.startswith("left"):
            return np.arange(n // 2)
        if cam.startswith("right"):
            return np.arange(n // 2, n)
        return np.arange(n)

    def _render(self, cam: str) -> np.ndarray:
        img = self._backgrounds[cam].copy()  # (H, W, 3)
        h, w = img.shape[:2]
        joints = self._joints_for(cam)
        frac = (self.qpos[joints] - self._low[joints]) / (self._high[joints] - self._low[joints])
        width = max(w // len(joints), 1)
        for col, f in enumerate(frac):
            top = round((1.0 - float(f)) * (h - 1))
            img[top:, col * width : col * width + max(width - 1, 1)] = (230, 200, 60 + 12 * col)
        return img

    def observe(self) -> dict[str, Any]:
        images = {cam: self._render(cam) for cam in self.description.cameras}
        self._captures += 1
        return {"images": images, "qpos": self.qpos.copy(), "tick": self._captures}

    def act(self, action: np.ndarray) -> None:
        target = np.clip(np.asarray(action, dtype=np.float32), self._low, self._high)
        self.qpos = self.qpos + self._alpha * (target - self.qpos)
        self.tick += 1

    def stop(self) -> None:
        """Nothing to do: the stand-in's joints stay where the last command left them."""


@dataclass(frozen=True)
class Episode:
    """A recorded episode: ``actions`` (N, A) float32, ``images`` {camera: uint8 (N, H, W, 3)},
    ``qpos`` (N, A) float32 (defaults to the actions)."""

    actions: np.ndarray
    images: Mapping[str, np.ndarray] = field(default_factory=dict)
    qpos: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.actions)
        if self.actions.ndim != 2 or n == 0:
            raise ValueError(f"Episode.actions must be (N, A) with N >= 1, got {self.actions.shape}")
        for cam, imgs in self.images.items():
            if imgs.dtype != np.uint8 or imgs.ndim != 4 or imgs.shape[0] != n or imgs.shape[-1] != 3:
                raise ValueError(
                    f"Episode.images[{cam!r}] is {imgs.dtype} {imgs.shape}; expected uint8 ({n}, H, W, 3)"
                )
        if self.qpos is not None and self.qpos.shape != self.actions.shape:
            raise ValueError(
                f"Episode.qpos is {self.qpos.shape}; expected {self.actions.shape} like the actions"
            )

    def __len__(self) -> int:
        return len(self.actions)

    def save(self, path: str | Path) -> None:
        """Write a ``.npz`` with ``actions``, ``qpos`` and ``images.<camera>`` (no pickle)."""
        arrays = {"actions": self.actions, **{f"images.{c}": v for c, v in self.images.items()}}
        if self.qpos is not None:
            arrays["qpos"] = self.qpos
        np.savez(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Episode:
        with np.load(path, allow_pickle=False) as f:
            if "actions" not in f.files:
                raise ValueError(
                    f"{path} has no 'actions' array (found {f.files}); write it with Episode.save"
                )
            images = {k.split(".", 1)[1]: f[k] for k in f.files if k.startswith("images.")}
            qpos = f["qpos"].astype(np.float32) if "qpos" in f.files else None
            return cls(f["actions"].astype(np.float32), images, qpos)


class ReplayRobot:
    """Plays a recorded episode open-loop: ``observe`` returns recorded frame i, ``act`` logs the
    command it was given in :attr:`commands` and advances to frame i+1 (the last frame repeats once
    the episode is over; :attr:`done` tells). Compare :attr:`commands` with ``episode.actions``."""

    def __init__(self, episode: Episode, description: RobotDescription | None = None) -> None:
        self.episode = episode
        if description is None:
            h, w = next(iter(episode.images.values())).shape[1:3] if episode.images else (224, 224)
            description = aloha_description(cameras=tuple(episode.images), image_size=(h, w))
        if description.action_dim != episode.actions.shape[1]:
            raise ValueError(
                f"episode has {episode.actions.shape[1]} joints, the description {description.action_dim}"
            )
        self.description = description
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.index, self.commands = 0, []
        self._captures = 0  # observations taken: each a new sample, as a real arm's sensors give

    @property
    def done(self) -> bool:
        return self.index >= len(self.episode)

    def observe(self) -> dict[str, Any]:
        i = min(self.index, len(self.episode) - 1)
        qpos = self.episode.qpos if self.episode.qpos is not None else self.episode.actions
        self._captures += 1
        return {
            "images": {c: v[i] for c, v in self.episode.images.items()},
            "qpos": qpos[i].copy(),
            "tick": self._captures,
        }

    def act(self, action: np.ndarray) -> None:
        self.commands.append(np.asarray(action, dtype=np.float32).copy())
        self.index += 1

    def stop(self) -> None:
        """Nothing to do: a replay drives no hardware."""


def playback_infer(episode: Episode, chunk_size: int) -> Callable[[dict[str, Any]], np.ndarray]:
    """The playback baseline as an ``infer`` function: for the observation of tick t it returns the
    recorded actions t .. t+H-1 (the last one repeated past the end), ignoring the images."""
    actions = episode.actions.astype(np.float32)

    def infer(model_input: dict[str, Any]) -> np.ndarray:
        t = int(model_input.get("tick", 0))
        idx = np.minimum(np.arange(t, t + chunk_size), len(actions) - 1)
        return actions[idx]  # (H, A)

    return infer
