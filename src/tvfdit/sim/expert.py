"""Scripted experts: end-effector waypoints on the mocap scene, joints replayed in the joint scene.

For a seed, the object poses are known (:func:`tvfdit.sim.scenes.object_poses`). The planner turns
them into a few timed waypoints per arm (gripper pose and opening); between waypoints the gripper
follows a minimum-jerk profile (zero velocity and acceleration at every waypoint) with slerp for
the orientation. The mocap scene executes the plan (the mocap bodies drag the grippers through weld
constraints); its joint positions after each control step, with the *commanded* gripper openings,
form the 14-D joint trajectory. Replayed as joint targets in the joint-controlled scene it yields
the demonstration; an episode counts only if the replay reaches the top reward stage (4).

Plans (world frame: x to the right arm, y away from the robots' bases, z up; meters):

- transfer_cube: the right arm tilts down, opens, descends on the cube, grasps it and carries it to
  a meeting point above the table centre; the left arm, turned sideways, comes in from the left,
  grasps the cube there; the right arm lets go and backs off to the right.
- insertion: both arms tilt down and grasp their object at once (right: the peg, left: the socket),
  lift them to the meeting point and push the peg into the socket along x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from tvfdit.sim import scenes
from tvfdit.sim.aloha import AlohaSim, SimConfig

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


# ------------------------------------------------------------------------------ plans


@dataclass(frozen=True)
class Waypoint:
    """The gripper of one arm at control step ``t``: position (3,), orientation (w, x, y, z), opening 0..1."""

    t: int
    xyz: tuple[float, ...]
    quat: tuple[float, ...]
    grip: float


Pose = tuple[np.ndarray, np.ndarray]  # (xyz (3,), quat (4,))


def _wp(t: int, xyz: np.ndarray | tuple[float, ...], quat: np.ndarray | tuple, grip: float) -> Waypoint:
    return Waypoint(t, tuple(float(v) for v in xyz), tuple(float(v) for v in quat), float(grip))


# Orientations of the mocap frames (w, x, y, z). At rest each arm's fingers point along the mocap
# frame's x axis towards the other arm (left: +x, right: -x); the mocap point is at the fingertips.
_PITCH_DOWN = {"left": quat_axis_angle((0, 1, 0), 60), "right": quat_axis_angle((0, 1, 0), -60)}
_ROLLED = quat_axis_angle((1, 0, 0), 90)  # left gripper turned on its side: jaws close along z
# Control step at which the expert looks where the held objects are and aims the rest of the plan there.
HANDOVER_CHECK = {"transfer_cube": 250, "insertion": 285}
_REST_Z = {"red_box_joint": 0.02, "red_peg_joint": 0.01, "blue_socket_joint": 0.022}  # centres at rest


def _v(x: float, y: float, z: float) -> np.ndarray:
    """An offset (3,) in the world frame."""
    return np.array([x, y, z])


def _fingers(quat: np.ndarray, side: str) -> np.ndarray:
    """Unit vector along which the fingers of ``side`` point for mocap orientation ``quat``."""
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, quat)
    return r.reshape(3, 3)[:, 0] * (1.0 if side == "left" else -1.0)


def _rest(poses: dict[str, np.ndarray], joint: str) -> np.ndarray:
    """Where an object's centre lies once it has dropped onto the table (the sampler says z = 0.05)."""
    return np.array([poses[joint][0], poses[joint][1], _REST_Z[joint]])


def _grasp(centre: np.ndarray, quat: np.ndarray, side: str, depth: float, back: float = 0.0) -> np.ndarray:
    """Fingertip (mocap) position that puts ``centre`` ``depth`` m inside the jaws, ``back`` m retracted."""
    return centre + (depth - back) * _fingers(quat, side)


def _plan_transfer_cube(
    poses: dict[str, np.ndarray], start: dict[str, Pose], seen: dict[str, np.ndarray] | None
) -> dict[str, list[Waypoint]]:
    cube = _rest(poses, "red_box_joint")
    held = np.array([0.0, 0.5, 0.25])  # planned cube centre at the hand-over
    if seen is not None:  # where the right hand actually holds it at the checkpoint
        held_seen = seen["red_box_joint"]
    else:
        held_seen = held
    down, side = _PITCH_DOWN["right"], _ROLLED
    (l0, lq0), (r0, rq0) = start["left"], start["right"]
    grip_r = _grasp(cube, down, "right", 0.03)
    pre_r = _grasp(cube, down, "right", 0.03, back=0.06) + _v(0, 0, 0.04)
    hand_r = _grasp(held, down, "right", 0.03)
    wait_l = _grasp(held, side, "left", 0.015, back=0.10)
    grip_l = _grasp(held_seen, side, "left", 0.015)
    right = [
        _wp(0, r0, rq0, 0.0),
        _wp(90, pre_r, down, 1.0),  # above and behind the cube, open
        _wp(130, grip_r, down, 1.0),  # fingers around it
        _wp(160, grip_r, down, 0.0),  # grasp
        _wp(180, grip_r + _v(0, 0, 0.05), down, 0.0),  # lift
        _wp(250, hand_r, down, 0.0),  # carry to the hand-over point
        _wp(325, hand_r, down, 0.0),
        _wp(345, hand_r, down, 1.0),  # let go once the left arm holds it
        _wp(370, hand_r + _v(0.08, 0, 0.06), down, 1.0),  # back off
        _wp(400, hand_r + _v(0.08, 0, 0.06), down, 1.0),
    ]
    left = [
        _wp(0, l0, lq0, 0.0),
        _wp(120, wait_l, side, 1.0),  # wait beside the hand-over point, open
        _wp(HANDOVER_CHECK["transfer_cube"], wait_l, side, 1.0),
        _wp(290, grip_l, side, 1.0),  # slide in around the cube where it is
        _wp(320, grip_l, side, 0.0),  # grasp
        _wp(350, grip_l, side, 0.0),
        _wp(385, grip_l + _v(-0.08, 0, 0), side, 0.0),  # pull it away
        _wp(400, grip_l + _v(-0.08, 0, 0), side, 0.0),
    ]
    return {"left": left, "right": right}


def _plan_insertion(
    poses: dict[str, np.ndarray], start: dict[str, Pose], seen: dict[str, np.ndarray] | None
) -> dict[str, list[Waypoint]]:
    peg, socket = _rest(poses, "red_peg_joint"), _rest(poses, "blue_socket_joint")
    dr, dl = _PITCH_DOWN["right"], _PITCH_DOWN["left"]
    (l0, lq0), (r0, rq0) = start["left"], start["right"]
    meet = np.array([0.0, 0.5, 0.2])
    peg_at, socket_at = meet + _v(0.16, 0, 0), meet + _v(-0.06, 0, 0)  # planned centres, facing each other
    tip_r, tip_l = _grasp(peg_at, dr, "right", 0.02), _grasp(socket_at, dl, "left", 0.02)
    # The push: the socket moves to meet - 4.5 cm, the peg to 9 cm right of it (peg tip 1 cm past the
    # pin's end), both on the socket's axis. With the objects seen at the checkpoint, correct for
    # where each hand actually holds its object.
    socket_end = meet + _v(-0.045, 0, 0)
    peg_end = socket_end + _v(0.09, 0, 0)
    seen_peg = seen["red_peg_joint"] if seen is not None else peg_at
    seen_socket = seen["blue_socket_joint"] if seen is not None else socket_at
    push_l = tip_l + (socket_end - seen_socket)
    line_r = tip_r + (socket_end + _v(0.16, 0, 0) - seen_peg)  # on the socket's axis, 7 cm out
    push_r = tip_r + (peg_end - seen_peg)
    check = HANDOVER_CHECK["insertion"]
    right = [
        _wp(0, r0, rq0, 0.0),
        _wp(110, _grasp(peg, dr, "right", 0.02, back=0.06) + _v(0, 0, 0.04), dr, 1.0),
        _wp(150, _grasp(peg, dr, "right", 0.02), dr, 1.0),
        _wp(180, _grasp(peg, dr, "right", 0.02), dr, 0.0),
        _wp(200, _grasp(peg, dr, "right", 0.02) + _v(0, 0, 0.05), dr, 0.0),  # lift
        _wp(260, tip_r, dr, 0.0),  # facing the socket
        _wp(check, tip_r, dr, 0.0),
        _wp(310, line_r, dr, 0.0),  # line up with the socket's axis
        _wp(370, push_r, dr, 0.0),  # push in
        _wp(400, push_r, dr, 0.0),
    ]
    left = [
        _wp(0, l0, lq0, 0.0),
        _wp(110, _grasp(socket, dl, "left", 0.02, back=0.06) + _v(0, 0, 0.04), dl, 1.0),
        _wp(150, _grasp(socket, dl, "left", 0.02), dl, 1.0),
        _wp(180, _grasp(socket, dl, "left", 0.02), dl, 0.0),
        _wp(200, _grasp(socket, dl, "left", 0.02) + _v(0, 0, 0.05), dl, 0.0),
        _wp(260, tip_l, dl, 0.0),
        _wp(check, tip_l, dl, 0.0),
        _wp(310, push_l, dl, 0.0),
        _wp(400, push_l, dl, 0.0),
    ]
    return {"left": left, "right": right}


def plan_waypoints(
    task: str,
    poses: dict[str, np.ndarray],
    start: dict[str, Pose],
    seen: dict[str, np.ndarray] | None = None,
) -> dict[str, list[Waypoint]]:
    """The waypoints of each arm (``{"left": [...], "right": [...]}``) for objects at ``poses``
    (:func:`tvfdit.sim.scenes.object_poses`), from the mocap poses ``start`` (side -> (xyz, quat)).

    ``seen``: the objects' centres (joint -> (3,)) observed at step ``HANDOVER_CHECK[task]``, once
    the hands hold them; the waypoints after that step then aim at where the objects really are
    (those up to it do not depend on ``seen``).
    """
    scenes.task_spec(task)
    plan = _plan_transfer_cube if task == "transfer_cube" else _plan_insertion
    return plan(poses, start, seen)


def interpolate(waypoints: list[Waypoint], n_steps: int) -> np.ndarray:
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


# ------------------------------------------------------------------------------ execution


@dataclass
class ExpertEpisode:
    """One scripted demonstration, replayed in the joint scene.

    ``actions`` (N, 14) float32 joint targets; ``states`` (N, 14) float32 joint positions before
    each action; ``rewards`` (N,) int reward stage after each action; ``images`` {camera: uint8
    (N, H, W, 3)} before each action (empty if the sim renders no camera). ``mocap_max_reward`` is
    the best stage the plan reached in the mocap scene.
    """

    task: str
    seed: int
    actions: np.ndarray
    states: np.ndarray
    rewards: np.ndarray
    mocap_max_reward: int
    images: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def max_reward(self) -> int:
        return int(self.rewards.max())

    @property
    def success(self) -> bool:
        return self.max_reward >= scenes.MAX_REWARD

    def __len__(self) -> int:
        return len(self.actions)


class ScriptedExpert:
    """Plans and executes the scripted demonstration of ``task`` for a seed (the mocap scene is
    built once and reused)."""

    def __init__(self, task: str) -> None:
        self.task = task
        self.spec = scenes.task_spec(task)
        self._mocap = scenes.make_environment(task, mocap=True)

    def joint_trajectory(self, seed: int) -> tuple[np.ndarray, int]:
        """Run the plan in the mocap scene: ((N, 14) float32 joint targets, best reward stage)."""
        from gym_aloha.constants import normalize_puppet_gripper_position, unnormalize_puppet_gripper_position

        poses = scenes.object_poses(self.task, seed)
        self._mocap.task.poses = poses
        self._mocap.reset()
        data = self._mocap.physics.data
        start = {
            s: (data.mocap_pos[i].copy(), data.mocap_quat[i].copy()) for i, s in enumerate(("left", "right"))
        }
        n, check = self.spec.episode_len, HANDOVER_CHECK[self.task]
        plan = plan_waypoints(self.task, poses, start)
        left, right = interpolate(plan["left"], n), interpolate(plan["right"], n)  # (N, 8) each
        joints = np.empty((n, 14), dtype=np.float32)
        best = 0
        for t in range(n):
            if t == check:  # look where the hands hold the objects; re-aim the rest of the plan
                seen = {j: self._object_centre(j) for j in self.spec.objects}
                plan = plan_waypoints(self.task, poses, start, seen)
                left, right = interpolate(plan["left"], n), interpolate(plan["right"], n)
            step = self._mocap.step(np.concatenate([left[t], right[t]]))  # (16,)
            best = max(best, int(step.reward))
            joints[t] = step.observation["qpos"]
            # the commanded opening, not the fingers' lagging position (as the ctrl reads it back)
            for i, g in ((6, left[t, 7]), (13, right[t, 7])):
                joints[t, i] = normalize_puppet_gripper_position(unnormalize_puppet_gripper_position(g))
        return joints, best

    def _object_centre(self, joint: str) -> np.ndarray:
        physics = self._mocap.physics
        adr = physics.model.jnt_qposadr[physics.model.name2id(joint, "joint")]
        return physics.data.qpos[adr : adr + 3].copy()

    def episode(self, seed: int, sim: AlohaSim | None = None) -> ExpertEpisode:
        """Plan, execute on the mocap scene, replay the joints in ``sim`` (a joint scene of the same
        task; a camera-less one is made if None) and record states, images and rewards."""
        actions, mocap_best = self.joint_trajectory(seed)
        return self.replay(seed, actions, mocap_best, sim)

    def replay(
        self, seed: int, actions: np.ndarray, mocap_best: int = -1, sim: AlohaSim | None = None
    ) -> ExpertEpisode:
        """Replay joint targets ``actions`` (N, 14) from ``seed``'s start in ``sim`` and record it."""
        own = sim is None
        if sim is None:
            sim = AlohaSim(SimConfig(task=self.task, cameras=()), seed=seed)
        if sim.config.task != self.task:
            raise ValueError(f"the sim runs {sim.config.task!r}, the expert {self.task!r}")
        sim.reset(seed)
        n = len(actions)
        states = np.empty((n, 14), dtype=np.float32)
        rewards = np.empty(n, dtype=np.int64)
        frames: dict[str, list[np.ndarray]] = {c: [] for c in sim.config.cameras}
        for t in range(n):
            obs = sim.observe()
            states[t] = obs["qpos"]
            for c, img in obs["images"].items():
                frames[c].append(img)
            sim.act(actions[t])
            rewards[t] = sim.reward
        if own:
            sim.close()
        images = {c: np.stack(v) for c, v in frames.items() if v}
        return ExpertEpisode(self.task, int(seed), actions, states, rewards, mocap_best, images)
