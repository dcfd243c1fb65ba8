"""Small robots and specs for the runtime tests (numpy only; the torch fake is in torch_fakes.py)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from tvfdit.runtime.robot import RobotDescription, aloha_description
from tvfdit.runtime.spec import PolicySpec

CAMERAS = ("top", "left_wrist", "right_wrist")
SMALL = (16, 16)


def small_spec(**changes: Any) -> PolicySpec:
    fields = dict(cameras=CAMERAS, n_frames=3, frame_stride=1, image_size=SMALL, action_dim=14, chunk_size=32)
    return PolicySpec(**{**fields, **changes})


def wide_description() -> RobotDescription:
    """ALOHA cameras and rate, but limits wide enough that the fake model's tick-encoded actions pass."""
    d = aloha_description(image_size=SMALL)
    n = d.action_dim
    return RobotDescription(
        name="wide", joint_names=d.joint_names, joint_low=(-1e6,) * n, joint_high=(1e6,) * n,
        max_velocity=(1e9,) * n, home=(0.0,) * n, control_hz=50.0, cameras=d.cameras, image_size=SMALL,
    )  # fmt: skip


class CountingRobot:
    """Returns a new observation every call (tick = number of observes), records every command.

    ``stop_observing_at``: from that observe call on, return None (a dead camera).
    ``slow_observe``: {call index: seconds} to sleep inside observe (an overrun).
    """

    def __init__(self, description: RobotDescription | None = None, stop_observing_at: int | None = None,
                 slow_observe: dict[int, float] | None = None) -> None:  # fmt: skip
        self.description = description or wide_description()
        self.stop_observing_at, self.slow_observe = stop_observing_at, slow_observe or {}
        self.raise_when_stopped = False
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.n_observe, self.commands = 0, []
        self.qpos = np.zeros(self.description.action_dim, np.float32)

    def observe(self) -> dict[str, Any] | None:
        i = self.n_observe
        self.n_observe += 1
        if i in self.slow_observe:
            time.sleep(self.slow_observe[i])
        if self.stop_observing_at is not None and i >= self.stop_observing_at:
            if self.raise_when_stopped:
                raise TimeoutError("camera 'top' timed out")
            return None
        h, w = self.description.image_size
        img = np.full((h, w, 3), i % 256, np.uint8)
        return {"images": {c: img for c in self.description.cameras}, "qpos": self.qpos.copy(), "tick": i}

    def act(self, action: np.ndarray) -> None:
        self.commands.append(np.array(action, copy=True))
        self.qpos = np.asarray(action, np.float32)
