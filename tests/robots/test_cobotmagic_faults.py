"""Fault injection between a model and the Pipers: random NaN, inf, huge, wrong-shape and far
commands, dropped feedback frames, feedback that stops, random delays. Every command frame that
reaches the (emulated) arms' bus stays inside the Piper's limits and moves each joint at most one
tick's ``max_delta`` from the previous frame."""

import dataclasses
import math
import time

import numpy as np

from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config
from tvfdit.robots.cobotmagic.emulator import emulated_cobotmagic
from tvfdit.robots.cobotmagic.piper import GRIPPER_MAX_SPEED, JOINT_MAX_SPEED, millideg_limits

CONFIG = dataclasses.replace(load_config(EXAMPLE), feedback_timeout_s=0.05)  # stopped feedback trips it


def random_command(rng: np.random.Generator, home: np.ndarray) -> object:
    r = rng.random()
    a = home + rng.normal(0, 0.3, 14)
    if r < 0.15:
        a[rng.integers(14)] = np.nan
    elif r < 0.25:
        a[rng.integers(14)] = rng.choice([np.inf, -np.inf])
    elif r < 0.35:
        a = rng.choice([-1.0, 1.0], 14) * 10.0 ** rng.uniform(2, 30, 14)
    elif r < 0.4:
        return rng.normal(0, 1, int(rng.choice([0, 7, 13, 15])))
    elif r < 0.45:
        return None
    elif r < 0.65:
        a = rng.uniform(-10, 10, 14)
    return a.astype(np.float32)


def test_random_faults_never_put_a_frame_outside_the_limits_or_rate_bounds():
    rng = np.random.default_rng(7)
    robot = emulated_cobotmagic(
        CONFIG, start=CONFIG.home, drop_prob=0.2, jitter_s=0.004, seed=3, rate_hz=100.0
    )
    home = np.asarray(CONFIG.home, np.float32)
    refused = 0
    try:
        paused_until = {}
        for i in range(300):
            for arm, emu in robot.emulators.items():  # feedback of a follower stops for 0.1-0.3 s
                if arm.endswith("follower") and rng.random() < 0.01:
                    emu.feedback_paused.set()
                    paused_until[arm] = i + int(rng.integers(5, 15))
                if paused_until.get(arm) == i:
                    emu.feedback_paused.clear()
            try:
                robot.act(random_command(rng, home))
            except ValueError:
                refused += 1
            time.sleep(float(rng.uniform(0.0, 0.02)))
    finally:
        robot.close()
    low, high = millideg_limits()
    max_step = math.ceil(JOINT_MAX_SPEED / 50 * 180_000 / math.pi) + 1  # one tick at 3 rad/s, +1 rounding
    for arm in ("left_follower", "right_follower"):
        frames = list(robot.emulators[arm].commands)
        joints = {j: [] for j in range(6)}
        for f in frames:
            if f.can_id in (0x155, 0x156, 0x157):
                j = 2 * (f.can_id - 0x155)
                joints[j].append(f.values[0])
                joints[j + 1].append(f.values[1])
        assert len(joints[0]) > 150  # the arm was commanded through most of the run
        for j, values in joints.items():
            v = np.asarray(values)
            assert v.min() >= low[j] and v.max() <= high[j], f"{arm} joint {j + 1} left its limits"
            assert np.abs(np.diff(v)).max() <= max_step, f"{arm} joint {j + 1} jumped"
        cal = CONFIG.gripper[arm]
        um = np.asarray([f.values[0] for f in frames if f.can_id == 0x159])
        assert um.min() >= cal.closed_um and um.max() <= cal.open_um
        gripper_step = GRIPPER_MAX_SPEED / 50 * (cal.open_um - cal.closed_um) + 1
        assert np.abs(np.diff(um)).max() <= gripper_step
    assert refused == 0  # act() never raises on a bad command: the safety layer holds instead
