"""Fault injection: the whole control loop with a robot and a model that fail at random.

A seeded run of a few thousand ticks with single-tick glitches of the joint readings (NaN, inf,
out-of-limit and in-limit values, at the start and mid-run), camera errors and wrong images, model
stalls, bad chunks and model exceptions, the true arm always inside its limits. Every command that
reaches the robot is checked: finite, within the limits, and never more than one rate step from where
the arm really is. CI runs 1500 ticks; set TVFDIT_FAULT_TICKS for a
longer run (e.g. 20000).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from tvfdit.runtime.async_runner import AsyncPolicyRunner, RunnerConfig
from tvfdit.runtime.control_loop import ControlConfig, ControlLoop, TickRecord
from tvfdit.runtime.robot import aloha_description
from tvfdit.runtime.safety import SafetyConfig, SafetyLayer

from .helpers import SMALL, assert_safe_command, outside, small_spec

TICKS = int(os.environ.get("TVFDIT_FAULT_TICKS", "1500"))


class FaultyRobot:
    """ALOHA's limits; the arm is always inside them (a stiff servo: it is where it was last commanded),
    but its sensors glitch for single ticks (NaN, inf, 4.0, -1e30, a random value inside the limits) and
    its cameras fail at random.

    Logs every observation it returned (``observations``: (qpos, usable)) and every command, with the
    index of the last observation before it (``commands``: (command, n_observations))."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.description = aloha_description(image_size=SMALL)
        self.rng = rng
        self.q = np.asarray(self.description.home, np.float32).copy()
        self.q[1] = self.description.joint_low[1] + 0.01  # a shoulder just inside its limit
        self.q[13] = 1.0  # a gripper fully open
        self.start = self.q.copy()
        self.tick = 0
        self.observations: list[tuple[np.ndarray | None, bool]] = []
        self.commands: list[tuple[np.ndarray, int]] = []
        self.stops = 0

    def reset(self, seed: int | None = None) -> None:
        pass

    def stop(self) -> None:
        self.stops += 1

    def observe(self) -> dict[str, Any] | None:
        r = self.rng.random()
        self.tick += 1
        h, w = SMALL
        images = {c: np.full((h, w, 3), self.tick % 256, np.uint8) for c in self.description.cameras}
        qpos, usable = self.q.copy(), True
        if r < 0.04:
            self.observations.append((None, False))
            raise TimeoutError("camera 'top' timed out")
        if r < 0.07:
            self.observations.append((None, False))
            return None
        if r < 0.10:
            images["left_wrist"] = np.zeros((h + 1, w, 3), np.uint8)  # a camera at the wrong size
            usable = False
        elif r < 0.16:
            qpos[self.rng.integers(14)] = self.rng.choice([np.nan, np.inf, -np.inf])
            usable = False
        elif r < 0.19:
            qpos[self.rng.integers(14)] = self.rng.choice([4.0, 1e3, -1e30])  # a glitch, finite
            usable = True  # finite: the loop takes it (the safety layer judges it)
        elif r < 0.22:
            j = self.rng.integers(14)
            qpos[j] = self.rng.uniform(self.description.joint_low[j], self.description.joint_high[j])
        self.observations.append((qpos.copy() if usable else None, usable))
        return {"images": images, "qpos": qpos, "tick": self.tick}

    def act(self, action: np.ndarray) -> None:
        self.commands.append((np.array(action, copy=True), len(self.observations)))
        self.q = np.asarray(action, np.float32).copy()  # a stiff position servo


class FaultyModel:
    """Chunks that wander well past the joint limits, with random stalls, NaN, inf, wrong shapes,
    absurd values and exceptions."""

    def __init__(self, spec, rng: np.random.Generator, low: np.ndarray, high: np.ndarray) -> None:
        self.spec, self.rng, self.low, self.high = spec, rng, low, high

    def __call__(self, model_input: dict[str, Any]) -> Any:
        r = self.rng.random()
        if self.rng.random() < 0.05:
            time.sleep(self.rng.uniform(0.02, 0.08))  # a stall (the loop's timeouts are scaled to 500 Hz)
        H, A = self.spec.chunk_size, self.spec.action_dim
        span = self.high - self.low
        centre = self.low + span * self.rng.uniform(-0.3, 1.3, A)
        chunk = (centre + np.cumsum(self.rng.normal(0, 0.05, (H, A)), axis=0) * span).astype(np.float32)
        if r < 0.05:
            chunk[self.rng.integers(H), self.rng.integers(A)] = np.nan
        elif r < 0.08:
            chunk[:, self.rng.integers(A)] = np.inf
        elif r < 0.11:
            return chunk[:, : A // 2]
        elif r < 0.13:
            return chunk[: H // 2]
        elif r < 0.16:
            chunk *= 1e30
        elif r < 0.19:
            raise RuntimeError("CUDA error: an illegal memory access was encountered")
        return chunk


def test_random_faults_never_reach_the_robot():
    rng = np.random.default_rng(1919)
    robot = FaultyRobot(rng)
    d = robot.description
    spec = small_spec(n_frames=1)
    low, high = np.asarray(d.joint_low, np.float32), np.asarray(d.joint_high, np.float32)
    runner = AsyncPolicyRunner(
        FaultyModel(spec, np.random.default_rng(7), low, high),
        spec,
        RunnerConfig(max_consecutive_failures=10**6),
    )
    # 500 Hz: 10x the real rate, so a few thousand ticks take seconds; the timeouts are scaled alike
    safety = SafetyLayer(
        d, SafetyConfig(observation_timeout_s=0.02, action_timeout_s=0.05, startup_timeout_s=1.0)
    )
    records: list[TickRecord] = []
    loop = ControlLoop(robot, runner, safety, ControlConfig(rate_hz=500.0), on_tick=records.append)
    stats = loop.run(max_ticks=TICKS)

    assert stats.ticks == TICKS and robot.stops == 1  # the loop ran to the end and told the robot
    sent = [r.command for r in records if r.command is not None]
    assert len(sent) == len(robot.commands) > TICKS // 2
    # no command is ever more than one rate step from where the arm really is (the glitches at the
    # start and mid-run included), nor outside the limits
    true_q = robot.start
    for command, _ in robot.commands:
        assert_safe_command(d, command, true_q)
        assert np.all(outside(command, low, high) == 0)
        true_q = command
    assert stats.safety.fault is None  # single-tick glitches are sensor faults, not a stuck arm
    # every kind of fault was injected and handled
    r, s = stats.runner, stats.safety
    assert r.rejected_chunks > 10 and r.failed_inferences > 5 and r.inferences > 20
    assert stats.observe_errors > 50 and stats.stale_observations > 20
    assert s.watchdog_trips > 0 and s.clamped_ticks > 0 and s.rate_limited_ticks > 0
    assert s.sensor_faults > TICKS // 50  # the finite glitches were seen and refused
    assert {"chunk", "watchdog"} <= set(stats.sources)
    print(f"\n{stats.summary()}\ncommands sent {len(robot.commands)}, all checked")  # pytest -s shows it
