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
        self.n_observe, self.commands, self.stops = 0, [], 0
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

    def stop(self) -> None:
        self.stops += 1


def outside(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return np.maximum(low - x, 0) + np.maximum(x - high, 0)


def assert_safe_command(
    description: RobotDescription, command: Any, reference: np.ndarray, max_step: Any = None
) -> None:
    """The safety layer's three invariants for one command sent after ``reference`` (the previous
    command, or the measured start): finite; within the joint limits, or moving back into them at the
    rate limit; and within the rate limit of the reference (``max_step``, the step allowed for the time
    since the reference was sent, where given; else one control tick's ``max_delta``). Exact in float32 (compared in float64);
    1e-6 rad of slack only on the back-into-limits distance (a rounding of one ulp)."""
    low = np.asarray(description.joint_low, np.float32).astype(np.float64)
    high = np.asarray(description.joint_high, np.float32).astype(np.float64)
    md = np.asarray(description.max_delta, np.float32).astype(np.float64)
    if max_step is not None:  # the step allowed for the time since the reference was sent
        assert np.all(np.asarray(max_step, np.float64) <= md + 1e-12), f"step {max_step} beyond a tick's"
        md = np.asarray(max_step, np.float32).astype(np.float64)
    c = np.asarray(command)
    assert c.dtype == np.float32 and c.shape == low.shape, f"command {c.dtype} {c.shape}"
    c64, r64 = c.astype(np.float64), np.asarray(reference, np.float32).astype(np.float64)
    assert np.all(np.isfinite(c64)), f"non-finite command {c.tolist()}"
    step = np.abs(c64 - r64)
    assert np.all(step <= md), f"rate limit broken: step {step.tolist()} > {md.tolist()}"
    d_c, d_r = outside(c64, low, high), outside(r64, low, high)
    ok = (d_c == 0) | (d_c <= np.maximum(d_r - md, 0) + 1e-6)
    assert np.all(ok), f"joint limits broken: outside by {d_c.tolist()} after {d_r.tolist()}"
