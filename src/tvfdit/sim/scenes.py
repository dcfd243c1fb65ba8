"""The ALOHA MuJoCo scenes of ``gym-aloha``: tasks, the seed -> object pose mapping, physics loading.

Two scenes per task, both from the package's assets and task classes, driven through
``dm_control.rl.control.Environment``:

- the **joint** scene (``bimanual_viperx_<task>.xml``): 14-D joint-position action (6 joints + a
  gripper normalised 0 closed .. 1 open, per arm, left first);
- the **mocap** scene (``bimanual_viperx_end_effector_<task>.xml``): 16-D action, per arm a mocap
  pose (x, y, z, qw, qx, qy, qz) and a gripper; the scripted experts plan here. Its welds are made
  near-rigid (:func:`stiffen_welds`): as written they let the grippers trail the mocap by 5-12 cm;
  a weak spring on each forearm roll picks one of the wrist's two joint solutions
  (:func:`spring_forearm_rolls`).

Our task classes differ from the package's in two ways only: the initial object poses come from
the instance (set by the wrapper from its seed) instead of the module-level
``gym_aloha.tasks.sim.BOX_POSE`` global or an unseeded draw, and ``get_observation`` returns
proprioception only; the package's renders three 480x640 images on every step, we render the
cameras we need, at the size we need, when they are asked for (:mod:`tvfdit.sim.render`).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from tvfdit.sim import load_triton_first
from tvfdit.sim.names import GENERIC_TASKS, LAB_TASKS, TASKS  # noqa: F401  (TASKS: re-exported)

load_triton_first()  # before dm_control's GL stack (see there)

from dm_control import mujoco as dm_mujoco  # noqa: E402
from dm_control.mujoco import wrapper as dm_wrapper  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import base  # noqa: E402
from gym_aloha.constants import ASSETS_DIR, START_ARM_POSE  # noqa: E402
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask  # noqa: E402
from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask  # noqa: E402
from gym_aloha.utils import sample_box_pose, sample_insertion_pose  # noqa: E402

from tvfdit.sim.meshes import VISUAL_MESH_MM, SceneXML, light_visual_model  # noqa: E402

CONTROL_DT = 0.02  # s per control step (50 Hz); the physics runs 10 sub-steps of 2 ms
MAX_REWARD = 4  # the generic tasks' top stage; a lab task's is len(its stages)
# The lab scenes draw dozens of spheres, capsules and cylinders (granules, tubes, sockets), which
# MuJoCo tessellates at 28 x 16 facets by default; at 8 x 4, side by side in one process, three
# 224 px cameras rendered tube_arrangement in 10.6 ms instead of 15.9 and powder_transfer in 6.3
# instead of 9.6 (render p50, AMD EPYC; docs/benchmarks.md). Only the images change: the physics
# uses the exact primitives.
LAB_FACETS = (8, 4)  # slices, stacks


@dataclass(frozen=True)
class TaskSpec:
    """What distinguishes the tasks: scenes, movable objects (their free joints), episode length,
    the names of the reward stages and the steps at which the scripted expert looks and re-aims.

    ``stages[i]`` names reward stage ``i + 1`` (stage 0: nothing yet); the last stage is success.
    ``checks``: control steps at which the expert reads the joint scene (objects and hands) and
    re-plans the rest of its waypoints (:class:`tvfdit.sim.expert.ScriptedExpert`).
    """

    name: str
    objects: tuple[str, ...]  # free joints of the movable objects, in the order of the pose sampler
    episode_len: int  # control steps of a scripted demonstration (400 = 8 s at 50 Hz)
    stages: tuple[str, ...]
    checks: tuple[int, ...]
    lab: bool = False  # a tvfdit.sim.lab task (composed scene) rather than one of gym-aloha's
    # bumped when this task's demonstrations change alone (its scene or plan); the recordings'
    # manifest keeps it beside the experts' common version (tvfdit.sim.expert.expert_version)
    expert_revision: int = 0

    @property
    def max_reward(self) -> int:
        """The top reward stage: the task is solved when an episode reaches it."""
        return len(self.stages)

    def stage_name(self, stage: int) -> str:
        """``"0: nothing"`` .. ``"4: transferred"``: a stage with its name, for reports."""
        if not 0 <= stage <= self.max_reward:
            raise ValueError(f"{self.name} has reward stages 0..{self.max_reward}, not {stage}")
        return "nothing" if stage == 0 else self.stages[stage - 1]

    @property
    def joint_xml(self) -> str:
        return f"bimanual_viperx_{self.name}.xml"

    @property
    def mocap_xml(self) -> str:
        return f"bimanual_viperx_end_effector_{self.name}.xml"


_GENERIC_SPECS = {
    "transfer_cube": TaskSpec(
        "transfer_cube",
        ("red_box_joint",),
        400,
        ("right hand touches the cube", "cube lifted", "left hand touches the cube", "handed over"),
        (240,),
    ),
    "insertion": TaskSpec(
        "insertion",
        ("red_peg_joint", "blue_socket_joint"),
        400,
        ("peg or socket touched", "both grasped", "peg touches socket", "peg inserted"),
        (300,),
    ),
}


def task_spec(task: str) -> TaskSpec:
    if task in _GENERIC_SPECS:
        return _GENERIC_SPECS[task]
    if task in LAB_TASKS:
        return lab_task(task).spec
    raise ValueError(f"unknown sim task {task!r}; choose one of {list(TASKS)}")


def lab_task(task: str) -> Any:
    """The :class:`tvfdit.sim.lab.base.LabTask` of a lab task (its module is imported on first use)."""
    if task not in LAB_TASKS:
        raise ValueError(f"{task!r} is not a lab task; lab tasks: {list(LAB_TASKS)}")
    from tvfdit.sim.lab import get_lab_task

    return get_lab_task(task)


def object_poses(task: str, seed: int) -> dict[str, np.ndarray]:
    """The initial pose (x, y, z, qw, qx, qy, qz) of each movable object for ``seed``.

    Generic tasks use the package's samplers (``sample_box_pose`` / ``sample_insertion_pose``),
    which draw from ``np.random.RandomState(seed)``: the same seed gives the same poses as
    gym-aloha's own envs. A lab task's sampler may place more free bodies than its ``objects``
    (the granules of ``powder_transfer``).
    """
    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed={seed} must be in [0, 2**32)")
    spec = task_spec(task)
    if spec.lab:
        return lab_task(task).sample_poses(int(seed))
    poses = (sample_box_pose(int(seed)),) if task == "transfer_cube" else sample_insertion_pose(int(seed))
    return {name: np.asarray(p, dtype=np.float64) for name, p in zip(spec.objects, poses)}


def load_physics(xml: str | SceneXML, visual_mesh_mm: float = VISUAL_MESH_MM) -> dm_mujoco.Physics:
    """A ``dm_control.mujoco.Physics`` of one of gym-aloha's scenes, with shadows and multisampling
    off (the scene asks for a 4096 shadow map and 4x MSAA; without them rendering is ~6x faster) and
    the arms drawn with light meshes merged on a ``visual_mesh_mm`` grid (0: the scene's own meshes;
    :mod:`tvfdit.sim.meshes`: the physics is the same either way). ``xml``: the name of one of
    the package's scene files, or a lab task's composed scene (:class:`tvfdit.sim.meshes.SceneXML`)."""
    model = light_visual_model(xml if isinstance(xml, SceneXML) else ASSETS_DIR / xml, visual_mesh_mm)
    physics = dm_mujoco.Physics.from_model(dm_wrapper.MjModel(model))
    physics.model.vis.quality.shadowsize = 0
    physics.model.vis.quality.offsamples = 0
    return physics


def set_object_poses(physics: Any, poses: dict[str, np.ndarray]) -> None:
    """Write each object's 7-D pose into the free joint's ``qpos`` (and zero its velocity); a pose of
    n < 7 values goes to the n one-dof joints that start at the named one (a body that only slides:
    the granules of ``powder_transfer``)."""
    for joint, pose in poses.items():
        jid = physics.model.name2id(joint, "joint")
        adr, vadr = physics.model.jnt_qposadr[jid], physics.model.jnt_dofadr[jid]
        n = len(pose)
        physics.data.qpos[adr : adr + n] = pose
        physics.data.qvel[vadr : vadr + (6 if n == 7 else n)] = 0.0


# The welds' impedance in the XML (solimp ".25 .25 0.001") is too soft for the arms' joint friction
# (frictionloss 30-60) and gravity: the grippers trail their mocap targets by 5-12 cm (measured with
# MuJoCo 3.x). A near-rigid impedance with the XML's own time constant tracks to a few millimetres.
WELD_SOLIMP = (0.99, 0.99, 0.001, 0.5, 2.0)
WELD_SOLREF = (0.01, 1.0)
HANDS = ("left", "right")  # mocap body i drives hand HANDS[i]

# A weld fixes a hand's pose, not the joints that reach it. Where the wrist angle passes 0, the
# forearm roll and the wrist rotation line up and only their sum is fixed, so the physics picks
# either of two branches: roll ~0, or roll ~+-pi with the wrist rotation ~-+pi and the wrist angle
# mirrored. The same hand motion, two joint trajectories that nothing in the first images tells
# apart: a policy trained on both averages them into a wrist that is neither. Without a spring,
# 4 of 20 transfer_cube seeds took the second branch (approach noise 5 cm); a spring of 10 N m/rad
# towards roll 0 (mocap scene only) leaves 0 of 50, at 49/50 expert successes (50 N m/rad: 17/20).
FOREARM_SPRING = 10.0  # N m / rad


def stiffen_welds(physics: dm_mujoco.Physics) -> None:
    """Give every weld equality of ``physics`` the impedance :data:`WELD_SOLIMP` / :data:`WELD_SOLREF`."""
    model = physics.model
    for i in range(model.neq):
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_solimp[i] = WELD_SOLIMP
            model.eq_solref[i] = WELD_SOLREF


def spring_forearm_rolls(physics: dm_mujoco.Physics, stiffness: float = FOREARM_SPRING) -> None:
    """A spring of ``stiffness`` N m/rad pulling each arm's forearm roll towards 0 (see
    :data:`FOREARM_SPRING`)."""
    model = physics.model
    for j in range(model.njnt):
        if model.joint(j).name.endswith("/forearm_roll"):
            model.jnt_stiffness[j] = stiffness
            model.qpos_spring[model.jnt_qposadr[j]] = 0.0


@dataclass(frozen=True)
class WeldOffset:
    """Where the weld ``mocap_<side> -> vx300s_<side>/gripper_link`` holds the gripper relative to
    its mocap frame: ``p_g = p_m + R_m relpos``, ``q_g = q_m * relquat``."""

    relpos: np.ndarray  # (3,)
    relquat: np.ndarray  # (4,) w, x, y, z


def weld_offsets(model: Any) -> dict[str, WeldOffset]:
    """The weld offset of each hand (``{"left": ..., "right": ...}``) of a mocap scene's model.

    The welds have no ``relpose`` in the XML, so MuJoCo keeps the relative pose of the reference
    configuration: the gripper link sits 13.5 cm back along the fingers from the mocap frame, whose
    origin is thus between the fingers, 2 cm short of their tips (the grasp point).
    """
    out = {}
    for i in range(model.neq):
        mocap = model.body_mocapid[model.eq_obj1id[i]]
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD and mocap >= 0:
            out[HANDS[mocap]] = WeldOffset(model.eq_data[i, 3:6].copy(), model.eq_data[i, 6:10].copy())
    return out


def hand_pose(physics: Any, side: str, offset: WeldOffset) -> tuple[np.ndarray, np.ndarray]:
    """The mocap pose ((3,), (4,)) at which the weld ``offset`` holds ``side``'s gripper where it is
    now; works in the joint scene too (same arms), so the two scenes' hands can be compared."""
    body = physics.model.name2id(f"vx300s_{side}/gripper_link", "body")
    inv, q_m = np.empty(4), np.empty(4)
    mujoco.mju_negQuat(inv, offset.relquat)
    mujoco.mju_mulQuat(q_m, physics.data.xquat[body], inv)
    r_m = np.empty(9)
    mujoco.mju_quat2Mat(r_m, q_m)
    return physics.data.xpos[body] - r_m.reshape(3, 3) @ offset.relpos, q_m


def align_mocap_to_grippers(physics: dm_mujoco.Physics) -> None:
    """Put each mocap body where its weld holds the gripper at its current pose.

    The package's ``initialize_robots`` puts the mocap bodies at the gripper links instead, which
    yanks both arms 13.5 cm on the first step (:func:`weld_offsets`); we place them where the weld
    is already satisfied.
    """
    physics.forward()
    for side, offset in weld_offsets(physics.model).items():
        mocap = HANDS.index(side)
        physics.data.mocap_pos[mocap], physics.data.mocap_quat[mocap] = hand_pose(physics, side, offset)


class _OwnedPoses:
    """Mixed into the package's task classes: start poses from ``self.poses``, no images.

    ``poses`` must be set (by the wrapper, from its seed) before ``Environment.reset``, which calls
    :meth:`initialize_episode` inside ``physics.reset_context()``.
    """

    poses: dict[str, np.ndarray] | None = None

    def initialize_episode(self, physics: Any) -> None:
        if self.poses is None:
            raise RuntimeError(f"{type(self).__name__}.poses is unset; the wrapper sets it before reset")
        if hasattr(self, "initialize_robots"):  # mocap scene: joints, closed grippers, mocap bodies
            self.initialize_robots(physics)
            align_mocap_to_grippers(physics)
        else:  # joint scene: joints and their position targets at the start pose
            physics.named.data.qpos[:16] = START_ARM_POSE
            np.copyto(physics.data.ctrl, START_ARM_POSE)
        set_object_poses(physics, self.poses)
        base.Task.initialize_episode(self, physics)

    def get_observation(self, physics: Any) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["qpos"] = self.get_qpos(physics)  # (14,) joints, grippers normalised
        obs["qvel"] = self.get_qvel(physics)
        obs["env_state"] = physics.data.qpos.copy()[16:]  # object poses
        return obs


class JointTransferCube(_OwnedPoses, TransferCubeTask):
    """Joint scene, cube transfer; reward stages from ``TransferCubeTask``."""


class JointInsertion(_OwnedPoses, InsertionTask):
    """Joint scene, peg insertion; reward stages from ``InsertionTask``."""


class MocapTransferCube(_OwnedPoses, TransferCubeEndEffectorTask):
    """Mocap scene, cube transfer."""


class MocapInsertion(_OwnedPoses, InsertionEndEffectorTask):
    """Mocap scene, peg insertion."""


_TASK_CLASSES = {
    ("transfer_cube", False): JointTransferCube,
    ("insertion", False): JointInsertion,
    ("transfer_cube", True): MocapTransferCube,
    ("insertion", True): MocapInsertion,
}


def make_environment(
    task: str, mocap: bool = False, visual_mesh_mm: float = VISUAL_MESH_MM
) -> control.Environment:
    """``dm_control.rl.control.Environment`` of the joint (or mocap) scene of ``task``; set
    ``env.task.poses`` before ``env.reset()``. ``visual_mesh_mm`` as in :func:`load_physics`."""
    spec = task_spec(task)
    if spec.lab:
        lab = lab_task(task)
        physics = load_physics(lab.scene_xml(mocap), visual_mesh_mm)
        physics.model.vis.quality.numslices, physics.model.vis.quality.numstacks = LAB_FACETS
        dm_task = lab.dm_task(mocap)
    else:
        physics = load_physics(spec.mocap_xml if mocap else spec.joint_xml, visual_mesh_mm)
        dm_task = _TASK_CLASSES[task, mocap]()
    if mocap:
        stiffen_welds(physics)
        spring_forearm_rolls(physics)
    return control.Environment(
        physics,
        dm_task,
        time_limit=float("inf"),
        control_timestep=CONTROL_DT,
        flat_observation=False,
    )
