"""Scripted experts: end-effector waypoints on the mocap scene, joints replayed in the joint scene.

For a seed, the object poses are known (:func:`tvfdit.sim.scenes.object_poses`). The planner turns
them into a few timed waypoints per arm (grasp-point pose and gripper opening); between waypoints
the hand follows a minimum-jerk profile (zero velocity and acceleration at every waypoint) with
slerp for the orientation. The mocap scene executes the plan (the mocap bodies drag the grippers
through near-rigid welds, :func:`tvfdit.sim.scenes.stiffen_welds`); its joint positions after each
control step, with the *commanded* gripper openings, are the 14-D joint targets.

The joint scene runs in lockstep on those targets. At one checkpoint (:data:`CHECK`), once the
hands hold their objects, the expert looks at the *joint* scene (where the demonstration happens:
objects sit in the hands a little differently there than in the mocap scene) and re-aims the rest
of the plan at where the objects and hands really are. The episode's joint targets, replayed in a
fresh joint scene from the same seed, reproduce that run exactly; it counts only if it reaches the
top reward stage (4).

Plans (world frame: x to the right arm, y away from the robots' bases, z up; meters). The mocap
point of each hand is its grasp point, between the fingers 2 cm short of their tips:

- transfer_cube: the right hand, fingers pitched 60 degrees down, descends on the cube, grasps it
  and carries it to the hand-over point (0, 0.5, 0.25); the left hand, turned on its side (jaws
  closing vertically), waits left of it, then closes on the cube where it is, the right hand lets
  go and backs off, the left pulls the cube away.
- insertion: both hands pitch down and grasp their object at once (right: the peg, left: the
  socket), lift them to either side of (0, 0.5, 0.15); the right hand turns the peg onto the
  socket's axis and pushes it in until it meets the pin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tvfdit.sim import scenes
from tvfdit.sim.aloha import AlohaSim, SimConfig
from tvfdit.sim.waypoints import (  # noqa: F401  (re-exported: the plans' vocabulary)
    Pose,
    Waypoint,
    interpolate_waypoints,
    min_jerk,
    quat_axis_angle,
    quat_mul,
    slerp,
)
from tvfdit.sim.waypoints import pitched as _pitched
from tvfdit.sim.waypoints import rotate as _rotate
from tvfdit.sim.waypoints import rotation_between as _rotation_between
from tvfdit.sim.waypoints import v as _v
from tvfdit.sim.waypoints import wp as _wp
from tvfdit.sim.waypoints import x_axis as _x_axis

_DOWN = {"left": _pitched("left", 60), "right": _pitched("right", 60)}
_SIDEWAYS = quat_axis_angle((1, 0, 0), 90)  # left hand on its side: the jaws close along z
# Height of the grasp point when a hand closes on an object lying on the table (its centre's x, y).
_GRASP_Z = {"red_box_joint": 0.035, "red_peg_joint": 0.02, "blue_socket_joint": 0.02}
# Control step at which the expert looks where the held objects and the hands are (in the joint
# scene) and re-aims the rest of the plan; the waypoints up to it do not depend on what it sees.
CHECK = {task: scenes.task_spec(task).checks[0] for task in scenes.GENERIC_TASKS}
HANDOVER = np.array([0.0, 0.5, 0.25])  # transfer_cube: the right hand brings the cube here
MEET = np.array([0.0, 0.5, 0.15])  # insertion: the socket waits 10 cm left of it
# insertion: the peg's centre on the socket's axis, this far from the socket's centre: lined up
# (tip 3 cm from the mouth), then pushed in (its tip 5 mm past where it meets the 4 cm pin's end)
LINE_UP, PUSHED = 0.15, 0.095


def _pick(poses: dict[str, np.ndarray], joint: str, above: float = 0.0) -> np.ndarray:
    """Grasp point over an object lying on the table, ``above`` m higher than the grasp itself."""
    return np.array([poses[joint][0], poses[joint][1], _GRASP_Z[joint] + above])


def _tracking_error(seen: dict[str, np.ndarray], side: str, planned: np.ndarray) -> np.ndarray:
    """Planned minus actual grasp point of ``side`` at the checkpoint (the joint scene's lag)."""
    return planned - seen[side][:3]


def _plan_transfer_cube(
    poses: dict[str, np.ndarray],
    start: dict[str, Pose],
    seen: dict[str, np.ndarray] | None,
    approach: dict[str, np.ndarray],
) -> dict[str, list[Waypoint]]:
    (l0, lq0), (r0, rq0) = start["left"], start["right"]
    down, side = _DOWN["right"], _SIDEWAYS
    wait_l = HANDOVER + _v(-0.1, 0, -0.02)  # left of the cube, at its height, open
    # the left hand closes 1.5 cm right of and 1.8 cm above the cube's centre: planned, the cube
    # hangs 4 cm below the right hand's grasp point; seen, where it really is
    cube = HANDOVER + _v(0.005, 0, -0.038) if seen is None else seen["red_box_joint"][:3]
    grip_l = cube + _v(0.015, 0, 0.018)
    if seen is not None:
        grip_l = grip_l + _tracking_error(seen, "left", wait_l)
    right = [
        _wp(0, r0, rq0, 0.0),
        _wp(90, _pick(poses, "red_box_joint", above=0.095) + approach["right"], down, 1.0),  # above it, open
        _wp(130, _pick(poses, "red_box_joint"), down, 1.0),  # fingers around it
        _wp(170, _pick(poses, "red_box_joint"), down, 0.0),  # grasp
        _wp(200, HANDOVER + _v(0.05, 0, 0), down, 0.0),  # lift and carry
        _wp(220, HANDOVER, down, 0.0),
        _wp(310, HANDOVER, down, 0.0),  # hold until the left hand has it
        _wp(330, HANDOVER, down, 1.0),  # let go
        _wp(365, HANDOVER + _v(0.1, 0, 0), down, 1.0),  # back off
        _wp(400, HANDOVER + _v(0.1, 0, 0), down, 1.0),
    ]
    left = [
        _wp(0, l0, lq0, 0.0),
        _wp(100, wait_l, side, 1.0),
        _wp(CHECK["transfer_cube"], wait_l, side, 1.0),
        _wp(280, grip_l, side, 1.0),  # jaws around the cube where it is
        _wp(305, grip_l, side, 0.0),  # grasp
        _wp(335, grip_l, side, 0.0),  # while the right hand lets go
        _wp(375, grip_l + _v(-0.1, 0, 0), side, 0.0),  # pull it away
        _wp(400, grip_l + _v(-0.1, 0, 0), side, 0.0),
    ]
    return {"left": left, "right": right}


def _plan_insertion(
    poses: dict[str, np.ndarray],
    start: dict[str, Pose],
    seen: dict[str, np.ndarray] | None,
    approach: dict[str, np.ndarray],
) -> dict[str, list[Waypoint]]:
    (l0, lq0), (r0, rq0) = start["left"], start["right"]
    dl, dr = _DOWN["left"], _DOWN["right"]
    hold_l, hold_r = MEET + _v(-0.1, 0, 0), MEET + _v(LINE_UP - 0.1, 0, 0)
    if seen is None:  # planned: the objects' centres at the hands' grasp points, level
        socket, axis = hold_l, _v(1, 0, 0)
        peg, turn = hold_r, np.array([1.0, 0, 0, 0])
        hand = hold_r
    else:  # turn the peg parallel to the socket's axis (about the grasp point) and put it on it
        socket, axis = seen["blue_socket_joint"][:3], _x_axis(seen["blue_socket_joint"][3:])
        axis = axis if axis[0] > 0 else -axis  # from the socket's centre out through its right mouth
        peg_axis = _x_axis(seen["red_peg_joint"][3:])
        peg_axis = peg_axis if np.dot(peg_axis, axis) > 0 else -peg_axis
        turn = _rotation_between(peg_axis, axis)
        peg, hand = seen["red_peg_joint"][:3], seen["right"][:3]
    held = _rotate(turn, peg - hand)  # the peg's centre from the grasp point, once turned
    lag = _tracking_error(seen, "right", hold_r) if seen is not None else 0.0
    line_r = socket + LINE_UP * axis - held + lag
    push_r = socket + PUSHED * axis - held + lag
    dr_turned = quat_mul(turn, dr)
    check = CHECK["insertion"]
    left = [
        _wp(0, l0, lq0, 0.0),
        _wp(
            120, _pick(poses, "blue_socket_joint", above=0.11) + approach["left"], dl, 1.0
        ),  # above the socket
        _wp(170, _pick(poses, "blue_socket_joint"), dl, 1.0),  # fingers around its wall
        _wp(220, _pick(poses, "blue_socket_joint"), dl, 0.0),  # grasp
        _wp(285, hold_l, dl, 0.0),  # lift it to the meeting point and hold it there
        _wp(400, hold_l, dl, 0.0),
    ]
    right = [
        _wp(0, r0, rq0, 0.0),
        _wp(120, _pick(poses, "red_peg_joint", above=0.11) + approach["right"], dr, 1.0),  # above the peg
        _wp(170, _pick(poses, "red_peg_joint"), dr, 1.0),
        _wp(220, _pick(poses, "red_peg_joint"), dr, 0.0),  # grasp
        _wp(285, hold_r, dr, 0.0),  # lift it to face the socket
        _wp(check, hold_r, dr, 0.0),
        _wp(330, line_r, dr_turned, 0.0),  # on the socket's axis, tip 3 cm from its mouth
        _wp(390, push_r, dr_turned, 0.0),  # push in, slowly
        _wp(400, push_r, dr_turned, 0.0),
    ]
    return {"left": left, "right": right}


def plan_waypoints(
    task: str,
    poses: dict[str, np.ndarray],
    start: dict[str, Pose],
    seen: dict[str, np.ndarray] | dict[int, dict[str, np.ndarray]] | None = None,
    approach: dict[str, np.ndarray] | None = None,
) -> dict[str, list[Waypoint]]:
    """The waypoints of each hand (``{"left": [...], "right": [...]}``) for objects at ``poses``
    (:func:`tvfdit.sim.scenes.object_poses`), from the mocap poses ``start`` (side -> (xyz, quat)).

    ``seen``: what the expert saw in the joint scene at its check step(s), once the hands hold
    their objects: each object's pose (free joint -> (7,) x, y, z, qw, qx, qy, qz) and each hand's
    grasp-point pose (``"left"`` / ``"right"`` -> (7,), :func:`tvfdit.sim.scenes.hand_pose`). A
    generic task has one check (:data:`CHECK`) and takes that look itself; a lab task may have
    several and takes ``{check step: look}`` (:meth:`tvfdit.sim.lab.base.LabTask.plan`). The
    waypoints after a check then aim at where the objects really are (those up to it do not
    depend on it). ``approach``: side -> (3,) offset of the waypoint above the object a hand
    goes to first (None: none); the hand then corrects to the grasp itself, so a demonstration shows
    how to recover from an approach that is off.
    """
    spec = scenes.task_spec(task)
    zero = np.zeros(3)
    approach = {side: np.asarray((approach or {}).get(side, zero), dtype=np.float64) for side in scenes.HANDS}
    if spec.lab:
        looks = seen or {}
        if any(not isinstance(k, int) for k in looks):
            raise ValueError(f"{task}: seen must map check steps {spec.checks} to looks")
        return scenes.lab_task(task).plan(poses, start, looks, approach)
    if seen and all(isinstance(k, int) for k in seen):  # {check: look} for a generic task
        seen = seen.get(CHECK[task])
    plan = _plan_transfer_cube if task == "transfer_cube" else _plan_insertion
    return plan(poses, start, seen, approach)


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
        return self.max_reward >= scenes.task_spec(self.task).max_reward

    def __len__(self) -> int:
        return len(self.actions)


# The joint scene's position servos (no damping, kp 10-50 at the wrist) lag the mocap scene's joints
# while the arms move, enough to tilt a held peg off the socket's axis. Each target is led by this
# fraction of the twin's current lag (where it should be minus where it is; arm joints only, the
# grippers get their commanded opening). Measured over seeds 0..99 of insertion: 0.3 -> 85%,
# 0.5 .. 1.0 -> 100% (0 -> 0%).
LAG_GAIN = 0.8
# Bumped whenever the demonstration of a seed changes; a recording resumes only with the version that
# staged its episodes. 2: the forearm-roll spring (:data:`tvfdit.sim.scenes.FOREARM_SPRING`).
EXPERT_VERSION = 2


def expert_version(task: str) -> int | str:
    """The version of ``task``'s demonstrations a staged recording must share: :data:`EXPERT_VERSION`,
    with the task's own revision after a dot once it has one (``"2.1"``)."""
    revision = scenes.task_spec(task).expert_revision
    return EXPERT_VERSION if revision == 0 else f"{EXPERT_VERSION}.{revision}"


_ARM = np.r_[0:6, 7:13]  # the 12 arm joints of the 14-D vector


class ScriptedExpert:
    """Plans and executes the scripted demonstration of ``task`` for a seed (the mocap scene and
    its joint-scene twin are built once and reused)."""

    def __init__(self, task: str, approach_noise: float = 0.0) -> None:
        if approach_noise < 0:
            raise ValueError(f"approach_noise={approach_noise} must be >= 0 (metres)")
        self.task = task
        self.approach_noise = float(approach_noise)
        self.spec = scenes.task_spec(task)
        self._mocap = scenes.make_environment(task, mocap=True)
        self._twin = scenes.make_environment(task, mocap=False)
        self._offsets = scenes.weld_offsets(self._mocap.physics.model)

    def joint_trajectory(self, seed: int) -> tuple[np.ndarray, int]:
        """Run the plan in the mocap scene and the joint scene in lockstep: ((N, 14) float32 joint
        targets, best reward stage in the mocap scene).

        Target t is the mocap scene's joints after step t, plus :data:`LAG_GAIN` times the joint
        scene's lag behind the mocap scene's previous joints, with the commanded gripper openings.
        """
        from gym_aloha.constants import normalize_puppet_gripper_position, unnormalize_puppet_gripper_position

        poses = scenes.object_poses(self.task, seed)
        for env in (self._mocap, self._twin):
            env.task.poses = poses
            env.reset()
        data = self._mocap.physics.data
        start = {s: (data.mocap_pos[i].copy(), data.mocap_quat[i].copy()) for i, s in enumerate(scenes.HANDS)}
        n = self.spec.episode_len
        approach = self.approach_offsets(seed)
        plan = plan_waypoints(self.task, poses, start, approach=approach)
        left, right = (
            interpolate_waypoints(plan["left"], n),
            interpolate_waypoints(plan["right"], n),
        )  # (N, 8) each
        joints = np.empty((n, 14), dtype=np.float32)
        best = 0
        previous = self._mocap.task.get_qpos(self._mocap.physics)  # (14,) the mocap scene's joints
        reached = self._twin.task.get_qpos(self._twin.physics)  # (14,) the joint scene's
        looks: dict[int, dict[str, np.ndarray]] = {}
        for t in range(n):
            if t in self.spec.checks:  # look where the objects and hands are; re-aim the rest of the plan
                looks[t] = self._look(self._twin.physics)
                plan = plan_waypoints(self.task, poses, start, looks, approach)
                left, right = interpolate_waypoints(plan["left"], n), interpolate_waypoints(plan["right"], n)
            step = self._mocap.step(np.concatenate([left[t], right[t]]))  # (16,)
            best = max(best, int(step.reward))
            joints[t] = step.observation["qpos"]
            # the commanded opening, not the fingers' lagging position (as the ctrl reads it back)
            for i, g in ((6, left[t, 7]), (13, right[t, 7])):
                joints[t, i] = normalize_puppet_gripper_position(unnormalize_puppet_gripper_position(g))
            joints[t, _ARM] += LAG_GAIN * (previous - reached)[_ARM]  # lead by the joint scene's lag
            previous = step.observation["qpos"]
            # the joint scene takes the target as a replay sends it (float32 -> float64)
            reached = self._twin.step(joints[t].astype(np.float64)).observation["qpos"]
        return joints, best

    def approach_offsets(self, seed: int) -> dict[str, np.ndarray]:
        """Side -> (3,) horizontal offset of the first waypoint above an object, uniform in a disc of
        radius ``approach_noise``, fixed by the seed (all zero without noise)."""
        rng = np.random.default_rng([seed, 0x61707072])  # its own stream: the object poses are unchanged
        out = {}
        for side in scenes.HANDS:
            r = self.approach_noise * np.sqrt(rng.uniform())
            a = rng.uniform(0.0, 2 * np.pi)
            out[side] = np.array([r * np.cos(a), r * np.sin(a), 0.0])
        return out

    def _look(self, physics: object) -> dict[str, np.ndarray]:
        """Object poses (free joint -> (7,)) and hand grasp-point poses (side -> (7,)) in ``physics``."""
        seen = {}
        for joint in self.spec.objects:
            adr = physics.model.jnt_qposadr[physics.model.name2id(joint, "joint")]
            seen[joint] = physics.data.qpos[adr : adr + 7].copy()
        for side, offset in self._offsets.items():
            seen[side] = np.concatenate(scenes.hand_pose(physics, side, offset))
        return seen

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
