"""Waypoint plans for the scripted experts: quaternions (w, x, y, z), timed grasp-point waypoints,
and their minimum-jerk interpolation into per-step mocap targets.

Shared by the generic experts (:mod:`tvfdit.sim.expert`) and the lab tasks' planners
(:mod:`tvfdit.sim.lab`). World frame: x to the right arm, y away from the robots' bases, z up; meters.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# ------------------------------------------------------------------------------ quaternions (w, x, y, z)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``, in the body frame of ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_axis_angle(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    axis_arr = np.asarray(axis, dtype=np.float64)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis_arr / np.linalg.norm(axis_arr)])


def turn_about_z(degrees: float) -> np.ndarray:
    """A turn of ``degrees`` about the world's vertical (z)."""
    return quat_axis_angle((0, 0, 1), degrees)


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation from ``q0`` (s=0) to ``q1`` (s=1) along the shorter arc."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly equal: normalised lerp
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def min_jerk(s: float) -> float:
    """0 -> 1 with zero velocity and acceleration at both ends."""
    return s**3 * (10 - 15 * s + 6 * s**2)


@dataclass(frozen=True)
class Waypoint:
    """The grasp point of one hand at control step ``t``: position (3,), orientation (w, x, y, z), opening 0..1."""

    t: int
    xyz: tuple[float, ...]
    quat: tuple[float, ...]
    grip: float


Pose = tuple[np.ndarray, np.ndarray]  # (xyz (3,), quat (4,))


def wp(t: int, xyz: np.ndarray | tuple[float, ...], quat: np.ndarray | tuple, grip: float) -> Waypoint:
    return Waypoint(t, tuple(float(v) for v in xyz), tuple(float(v) for v in quat), float(grip))


def v(x: float, y: float, z: float) -> np.ndarray:
    """An offset (3,) in the world frame."""
    return np.array([x, y, z])


def pitched(side: str, degrees: float) -> np.ndarray:
    """Orientation of ``side``'s mocap frame with the fingers ``degrees`` below horizontal, pointing
    towards the other arm (at rest the mocap x axis is level; the left fingers point along +x, the
    right ones along -x)."""
    return quat_axis_angle((0, 1, 0), degrees if side == "left" else -degrees)


def x_axis(quat: np.ndarray) -> np.ndarray:
    """The x axis (3,) of a frame with orientation ``quat``."""
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=np.float64))
    return r.reshape(3, 3)[:, 0]


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (quaternion) taking unit vector ``a`` onto unit vector ``b``."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return quat_axis_angle(tuple(axis / s), np.rad2deg(np.arctan2(s, float(np.dot(a, b)))))


def rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, dtype=np.float64), np.asarray(quat, dtype=np.float64))
    return out


def interpolate_waypoints(waypoints: list[Waypoint], n_steps: int) -> np.ndarray:
    """(n_steps, 8): per control step t, the pose (xyz, quat) and opening to reach at its end (time t+1)."""
    out = np.empty((n_steps, 8))
    times = [w.t for w in waypoints]
    if times != sorted(times) or times[0] != 0 or times[-1] < n_steps:
        raise ValueError(f"waypoint times {times} must rise from 0 to at least {n_steps}")
    seg = 0
    for t in range(n_steps):
        now = t + 1
        while waypoints[seg + 1].t < now:
            seg += 1
        w0, w1 = waypoints[seg], waypoints[seg + 1]
        s = (now - w0.t) / (w1.t - w0.t)
        m = min_jerk(s)
        out[t, :3] = np.asarray(w0.xyz) + m * (np.asarray(w1.xyz) - np.asarray(w0.xyz))
        out[t, 3:7] = slerp(np.asarray(w0.quat), np.asarray(w1.quat), m)
        out[t, 7] = w0.grip + m * (w1.grip - w0.grip)
    return out
