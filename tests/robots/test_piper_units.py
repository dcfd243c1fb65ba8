"""Piper units: millidegrees and micrometres to radians and normalised grippers, and back; the limits."""

import math

import numpy as np
import pytest

from tvfdit.robots.cobotmagic.config import GripperCalibration
from tvfdit.robots.cobotmagic.piper import (
    JOINT_HIGH,
    JOINT_LOW,
    from_piper,
    gripper_to_um,
    millideg_limits,
    millideg_to_rad,
    piper_description,
    rad_to_millideg,
    to_piper,
    um_to_gripper,
)
from tvfdit.runtime.safety import SafetyLayer

CAL = GripperCalibration(open_um=62000, closed_um=2000)


def test_joint_conversion_matches_hand_computed_values():
    assert rad_to_millideg(np.array([math.pi / 2, -math.pi / 4, 0.001])) == [90000, -45000, 57]
    np.testing.assert_allclose(millideg_to_rad([180000, -1000]), [math.pi, -math.pi / 180000 * 1000])


def test_gripper_conversion_uses_the_calibration():
    assert gripper_to_um(0.0, CAL) == 2000 and gripper_to_um(1.0, CAL) == 62000
    assert gripper_to_um(0.25, CAL) == 17000
    assert um_to_gripper(32000, CAL) == 0.5
    assert gripper_to_um(7.0, CAL) == 62000 and gripper_to_um(-1.0, CAL) == 2000  # clipped to 0..1


def test_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = np.empty(7)
        q[:6] = rng.uniform(JOINT_LOW, JOINT_HIGH)
        q[6] = rng.uniform(0, 1)
        joints, um = to_piper(q, CAL)
        back = from_piper(joints, um, CAL)
        # one rounding step: half a millidegree, half a micrometre of a 60 mm stroke (and float32)
        np.testing.assert_allclose(back[:6], q[:6], atol=0.5 / 180000 * math.pi + 1e-6)
        assert abs(back[6] - q[6]) <= 0.5 / 60000 + 1e-6
        assert to_piper(back, CAL) == (joints, um)  # SDK units -> policy units -> SDK units is exact


def test_to_piper_clips_to_the_limits_and_refuses_non_finite():
    joints, um = to_piper(np.array([10.0, -10.0, 10.0, -10.0, 10.0, -10.0, 3.0]), CAL)
    low, high = millideg_limits()
    assert joints == [high[0], low[1], high[2], low[3], high[4], low[5]] and um == 62000
    assert low[1] == 0 and high[2] == 0 and high[0] == 149995  # 2.6179 rad
    with pytest.raises(ValueError, match="not finite"):
        to_piper(np.array([0, 0, 0, np.nan, 0, 0, 0.5]), CAL)
    with pytest.raises(ValueError, match="7 values"):
        to_piper(np.zeros(6), CAL)


def test_limits_are_the_sdks_own_table():
    from piper_sdk.piper_param.piper_param_manager import C_PiperParamManager

    sdk = C_PiperParamManager().GetPiperParamOrigin()
    for i in range(6):
        assert tuple(sdk["joint_limit"][f"j{i + 1}"]) == (JOINT_LOW[i], JOINT_HIGH[i])
    assert tuple(sdk["gripper_range"]) == (0.0, 0.07)


def test_the_safety_layer_clamps_a_piper_command_to_the_piper_limits():
    d = piper_description()
    assert d.action_dim == 14 and d.joint_names[7] == "right_joint1"
    assert d.max_delta[0] == pytest.approx(3.0 / 50) and d.max_delta[6] == pytest.approx(2.0 / 50)
    safety = SafetyLayer(d)
    start = np.zeros(14, np.float32)
    start[[1, 8]], start[[2, 9]] = 0.05, -0.05
    far = np.array([3.0, -1.0, 1.0, 2.0, -2.0, 3.0, 1.5] * 2, np.float32)  # every joint past a limit
    for k in range(3):  # three agreeing readings prove the start
        cmd = safety.step(k, far, start, now=k / 50).command
    np.testing.assert_allclose(cmd[:7], [0.06, 0.0, 0.0, 0.06, -0.06, 0.06, 0.04], atol=1e-6)
    for k in range(3, 200):
        cmd = safety.step(k, far, cmd, now=k / 50).command  # the arm follows
    high, low = np.asarray(d.joint_high, np.float32), np.asarray(d.joint_low, np.float32)
    np.testing.assert_array_equal(cmd, np.clip(far, low, high))  # ends at the limits, never past them
    assert cmd[1] == 0.0 and cmd[2] == 0.0 and cmd[0] == np.float32(2.6179)
