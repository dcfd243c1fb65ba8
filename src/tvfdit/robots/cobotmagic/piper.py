"""The AgileX Piper in policy units: limits, the dual-arm description, and the SDK's unit conversions.

Policy units: per arm 6 joint angles in rad, then the gripper normalised to 0 (closed) .. 1 (open)
through the arm's :class:`~tvfdit.robots.cobotmagic.config.GripperCalibration`. SDK units, both for
commands (``JointCtrl``, ``GripperCtrl``) and for feedback (``GetArmJointMsgs``, ``GetArmGripperMsgs``,
and the leaders' ``GetArmJointCtrl`` / ``GetArmGripperCtrl``): joints in integer 0.001 degrees
(millidegrees), the gripper stroke in integer 0.001 mm (micrometres).

The limits come from the SDK (piper_sdk 0.6.2):

* joint ranges: ``piper_param/piper_param_manager.py`` (``joint_limit``), the same table as the
  docstring of ``C_PiperInterface_V2.JointCtrl``;
* joint speed: ``piper_msgs/msg_v2/transmit/arm_motor_angle_limit_max_spd_config.py`` -- the
  firmware's ``max_joint_spd`` range is [0, 3000] x 0.001 rad/s, i.e. at most 3 rad/s per joint;
* gripper stroke: ``piper_param_manager.py`` (``gripper_range`` [0, 0.07] m).

The joints' speed bound here is 3 rad/s (the firmware's ceiling). The gripper's (2 /s: fully open to
closed in 0.5 s) is ours: the SDK documents no gripper speed.
"""

from __future__ import annotations

import math

import numpy as np

from tvfdit.robots.cobotmagic.config import GripperCalibration
from tvfdit.runtime.robot import RobotDescription

JOINT_LOW = (-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439)  # rad, joints 1..6
JOINT_HIGH = (2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439)
JOINT_MAX_SPEED = 3.0  # rad/s
GRIPPER_MAX_SPEED = 2.0  # normalised stroke per second
ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
MILLIDEG_PER_RAD = 180_000.0 / math.pi


def piper_description(
    home: tuple[float, ...] | None = None,
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist"),
    image_size: tuple[int, int] = (224, 224),
    control_hz: float = 50.0,
) -> RobotDescription:
    """Two Pipers (the CobotMagic's followers): 14 joints, left arm first, grippers 0..1."""
    low = (*JOINT_LOW, 0.0)
    high = (*JOINT_HIGH, 1.0)
    speed = (JOINT_MAX_SPEED,) * 6 + (GRIPPER_MAX_SPEED,)
    return RobotDescription(
        name="cobotmagic",
        joint_names=tuple(f"{side}_{j}" for side in ("left", "right") for j in ARM_JOINTS),
        joint_low=low * 2,
        joint_high=high * 2,
        max_velocity=speed * 2,
        home=tuple(home) if home is not None else (0.0,) * 14,
        control_hz=control_hz,
        cameras=tuple(cameras),
        image_size=tuple(image_size),
    )


def rad_to_millideg(q: np.ndarray) -> list[int]:
    """(6,) rad -> six ints in 0.001 degrees (rounded to the nearest), as ``JointCtrl`` takes them."""
    return [round(float(v) * MILLIDEG_PER_RAD) for v in np.asarray(q, dtype=np.float64)]


def millideg_to_rad(q: list[int] | tuple[int, ...] | np.ndarray) -> np.ndarray:
    """Six ints in 0.001 degrees -> (6,) float64 rad."""
    return np.asarray(q, dtype=np.float64) / MILLIDEG_PER_RAD


def gripper_to_um(g: float, cal: GripperCalibration) -> int:
    """Normalised 0..1 -> stroke in micrometres (rounded), by the calibration; clipped to 0..1 first."""
    g = min(max(float(g), 0.0), 1.0)
    return round(cal.closed_um + g * (cal.open_um - cal.closed_um))


def um_to_gripper(um: int, cal: GripperCalibration) -> float:
    """Stroke in micrometres -> normalised (not clipped: a reading past the calibration shows as such)."""
    return (float(um) - cal.closed_um) / (cal.open_um - cal.closed_um)


def to_piper(q: np.ndarray, cal: GripperCalibration) -> tuple[list[int], int]:
    """One arm's (7,) policy command -> (six joint millidegrees, gripper micrometres), clipped to the
    Piper's limits on the way (a last line behind the safety layer). Raises ValueError on a value
    that is not finite: nothing is sent then."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (7,):
        raise ValueError(f"one Piper takes 7 values (6 joints in rad + gripper 0..1), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"refusing a Piper command that is not finite: {q.tolist()}")
    joints = np.clip(q[:6], JOINT_LOW, JOINT_HIGH)
    return rad_to_millideg(joints), gripper_to_um(q[6], cal)


def from_piper(
    joints_mdeg: list[int] | tuple[int, ...], gripper_um: int, cal: GripperCalibration
) -> np.ndarray:
    """SDK feedback of one arm -> (7,) float32 in policy units."""
    out = np.empty(7, dtype=np.float64)
    out[:6] = millideg_to_rad(joints_mdeg)
    out[6] = um_to_gripper(gripper_um, cal)
    return out.astype(np.float32)


def millideg_limits() -> tuple[list[int], list[int]]:
    """The joint limits in the SDK's integer millidegrees (what a command frame may carry)."""
    return rad_to_millideg(np.asarray(JOINT_LOW)), rad_to_millideg(np.asarray(JOINT_HIGH))
