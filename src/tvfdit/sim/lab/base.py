"""What every lab task is made of: a composed scene, latched reward stages, a plan, prompts.

A lab scene is gym-aloha's ``transfer_cube`` scene (the same arms, actuators, table, lights and
cameras; in the mocap variant the same mocap bodies and welds) with the cube replaced by the task's
own bodies (:func:`compose_scene`). Its MJCF is composed as text with absolute include paths, so
nothing is written to disk and gym-aloha's files are used as installed.

Reward stages are *latched*: :class:`Progress` sees the physics after every control step and
returns the highest stage reached so far, in order (a stage counts only once every earlier one has
been reached). A generic task's reward is instantaneous (gym-aloha's contact tests); for both the
episode's outcome is its best stage, and the top stage is success.
"""

from __future__ import annotations

import collections
import re
from abc import ABC, abstractmethod
from collections.abc import Iterable
from typing import Any

import numpy as np
from dm_control.suite import base as dm_base
from gym_aloha.constants import ASSETS_DIR
from gym_aloha.tasks.sim import BimanualViperXTask
from gym_aloha.tasks.sim_end_effector import BimanualViperXEndEffectorTask

from tvfdit.sim import scenes
from tvfdit.sim.meshes import SceneXML
from tvfdit.sim.prompts import IRRELEVANT as IRRELEVANT_PROMPT  # noqa: F401  (for the tasks)
from tvfdit.sim.waypoints import Pose, Waypoint

# the geoms of each hand's two fingers (the contact geoms; their drawn twins do not collide)
FINGERS = {
    side: (f"vx300s_{side}/10_left_gripper_finger", f"vx300s_{side}/10_right_gripper_finger")
    for side in scenes.HANDS
}


# ------------------------------------------------------------------------------ scenes


def compose_scene(objects_xml: str, mocap: bool, extra_xml: str = "", name: str = "lab") -> SceneXML:
    """The MJCF of a lab scene: gym-aloha's arms and table with ``objects_xml`` (bodies for the
    worldbody) in place of the cube. ``extra_xml``: top-level elements to add (``<option>``,
    ``<asset>``, ``<default>``, ``<contact>``), the same in both scenes so that the mocap scene plans
    in the physics the joint scene replays."""
    source = (
        "bimanual_viperx_end_effector_transfer_cube.xml" if mocap else "bimanual_viperx_transfer_cube.xml"
    )
    text = (ASSETS_DIR / source).read_text()
    text, n_box = re.subn(r'\s*<body name="box".*?</body>', "\n" + objects_xml, text, count=1, flags=re.S)
    text, n_key = re.subn(r"\s*<keyframe>.*?</keyframe>", "", text, count=1, flags=re.S)
    if n_box != 1 or n_key != 1:  # a gym-aloha release with another layout
        raise RuntimeError(f"{ASSETS_DIR / source}: cannot find the cube's body and the keyframe to replace")
    text = text.replace('<include file="', f'<include file="{ASSETS_DIR}/')
    text = text.replace(
        "<mujoco>", f'<mujoco model="{name}">\n    <compiler meshdir="{ASSETS_DIR}"/>\n{extra_xml}', 1
    )
    return SceneXML(text, name=f"{name}_{'mocap' if mocap else 'joint'}")


def _f(values: Iterable[float]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def tube_geoms(
    prefix: str,
    inner_radius: float,
    wall: float,
    length: float,
    segments: int = 12,
    rgba: str = "0.85 0.9 1 0.6",
    bottom: bool = True,
    attrs: str = 'condim="4" friction="1 0.005 0.0001" solref="0.005 1"',
) -> str:
    """MJCF geoms of an open tube along the body's z axis, centred on the body origin: ``segments``
    wall boxes in a ring (MuJoCo has no hollow primitive, and a mesh's collision is its convex hull,
    which would fill the bore) and a closed bottom disc. Its bore keeps a circle of ``inner_radius``
    free; geoms are named ``{prefix}/wall{i}`` and ``{prefix}/bottom`` (the walls stand on the
    bottom)."""
    half = length / 2
    # with a bottom the walls stand on it: only the disc touches what the tube stands on (a standing
    # tube makes a few contacts, not a dozen boxes' corners on the floor)
    wall_half, wall_z = ((length - wall) / 2, wall / 2) if bottom else (half, 0.0)
    # boxes whose inner faces are tangent to the bore's circle; their width covers the ring's gaps
    width = 2 * (inner_radius + wall) * np.tan(np.pi / segments) * 1.05
    centre = inner_radius + wall / 2
    out = []
    for i in range(segments):
        a = 2 * np.pi * i / segments
        quat = (np.cos(a / 2), 0.0, 0.0, np.sin(a / 2))
        pos = (centre * np.cos(a), centre * np.sin(a), wall_z)
        out.append(
            f'<geom name="{prefix}/wall{i}" type="box" size="{_f((wall / 2, width / 2, wall_half))}" '
            f'pos="{_f(pos)}" quat="{_f(quat)}" rgba="{rgba}" {attrs}/>'
        )
    if bottom:
        out.append(
            f'<geom name="{prefix}/bottom" type="cylinder" size="{_f((inner_radius + wall, wall / 2))}" '
            f'pos="0 0 {-half + wall / 2:.6g}" rgba="{rgba}" {attrs}/>'
        )
    return "\n".join(out)


# ------------------------------------------------------------------------------ contacts


class GeomSets:
    """Named groups of geom ids of one model, and contact tests between groups."""

    def __init__(self, model: Any, groups: dict[str, Iterable[str]]) -> None:
        self.ids: dict[str, frozenset[int]] = {}
        for group, names in groups.items():
            ids = []
            for n in names:
                gid = model.name2id(n, "geom")
                if gid < 0:
                    raise ValueError(f"no geom {n!r} in the scene (group {group!r})")
                ids.append(gid)
            self.ids[group] = frozenset(ids)

    @staticmethod
    def prefixed(model: Any, prefix: str) -> list[str]:
        """Names of the model's geoms that start with ``prefix`` (drawn twins ``*/visual`` excluded)."""
        names = [model.id2name(g, "geom") or "" for g in range(model.ngeom)]
        return [n for n in names if n.startswith(prefix) and not n.endswith("/visual")]

    def pairs(self, physics: Any) -> set[tuple[int, int]]:
        """The (geom1, geom2) id pairs in contact now, both orders."""
        con = physics.data.contact
        n = physics.data.ncon
        g1, g2 = con.geom1[:n], con.geom2[:n]
        return set(zip(g1.tolist(), g2.tolist())) | set(zip(g2.tolist(), g1.tolist()))

    def touching(self, pairs: set[tuple[int, int]], a: str, b: str) -> bool:
        """Whether any geom of group ``a`` touches any geom of group ``b``."""
        ids_b = self.ids[b]
        return any(g1 in self.ids[a] and g2 in ids_b for g1, g2 in pairs)


def body_pose(physics: Any, body: str) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and rotation matrix (3, 3) of a body."""
    bid = physics.model.name2id(body, "body")
    return physics.data.xpos[bid].copy(), physics.data.xmat[bid].reshape(3, 3).copy()


# ------------------------------------------------------------------------------ stages


class Progress(ABC):
    """The latched reward stages of one episode, built on the episode's first physics state.

    :meth:`update` is called after every control step and returns the stage reached so far
    (0 .. ``spec.max_reward``, never decreasing). :meth:`metrics` are the episode's task figures
    (the transferred fraction of ``powder_transfer``, say), :meth:`failure` a task-specific failure
    cause seen so far (``None``: none), reported beside the stage a failed episode stopped before.
    """

    def __init__(self, task: LabTask, physics: Any) -> None:
        self.task = task
        self.stage = 0

    def update(self, physics: Any) -> int:
        while self.stage < self.task.spec.max_reward and self.reached(self.stage + 1, physics):
            self.stage += 1
        self.observe(physics)
        return self.stage

    @abstractmethod
    def reached(self, stage: int, physics: Any) -> bool:
        """Whether stage ``stage`` holds now (asked only once every stage below it was reached)."""

    def observe(self, physics: Any) -> None:  # noqa: B027  (optional)
        """Called after every step's stage update: keep the figures :meth:`metrics` reports."""

    def metrics(self) -> dict[str, float]:
        return {}

    def failure(self) -> str | None:
        return None


# ------------------------------------------------------------------------------ the task


class LabTask(ABC):
    """One lab task. Subclasses set :attr:`spec` and :attr:`objects_xml` and implement the sampler,
    the progress and the plan; :attr:`extra_xml` adds top-level MJCF to both scenes."""

    spec: scenes.TaskSpec
    objects_xml: str
    extra_xml: str = ""
    prompts: dict[str, str]  # {"irrelevant", "concise", "detailed"}: the paper's prompts
    per_episode_prompts: bool = False  # the prompts name a choice drawn per episode (prompt_variants(seed))

    def scene_xml(self, mocap: bool) -> SceneXML:
        return compose_scene(self.objects_xml, mocap, self.extra_xml, name=self.spec.name)

    @abstractmethod
    def sample_poses(self, seed: int) -> dict[str, np.ndarray]:
        """Free joint -> initial pose (7,) x, y, z, qw, qx, qy, qz, of every free body the task
        places (at least each of ``spec.objects``); a function of ``seed`` alone."""

    @abstractmethod
    def progress(self, physics: Any) -> Progress:
        """A fresh :class:`Progress` for an episode starting in ``physics``."""

    @abstractmethod
    def plan(
        self,
        poses: dict[str, np.ndarray],
        start: dict[str, Pose],
        looks: dict[int, dict[str, np.ndarray]],
        approach: dict[str, np.ndarray],
    ) -> dict[str, list[Waypoint]]:
        """Waypoints per hand (``{"left": [...], "right": [...]}``) from the mocap poses ``start``.

        ``looks[t]``: what the expert saw in the joint scene at check step ``t`` (``spec.checks``):
        each of ``spec.objects``' poses (7,) and each hand's grasp-point pose (``"left"`` /
        ``"right"`` -> (7,)). The plan is made first with no looks and again at each check; the
        waypoints up to a check must not depend on what it sees. ``approach``: side -> (3,) offset
        of the first waypoint above the first object a hand goes to (approach noise)."""

    def prompt_variants(self, seed: int | None = None) -> dict[str, str]:
        """The prompts of the three granularities (for ``seed``'s episode, where they depend on it)."""
        return dict(self.prompts)

    def dm_task(self, mocap: bool) -> dm_base.Task:
        """The dm_control task of the joint (or mocap) scene."""
        return (LabMocapTask if mocap else LabJointTask)(self)


class _LabTaskMixin(scenes._OwnedPoses):
    def __init__(self, lab: LabTask) -> None:
        super().__init__()
        self.lab = lab
        self.max_reward = lab.spec.max_reward
        self.progress: Progress | None = None

    def initialize_episode(self, physics: Any) -> None:
        super().initialize_episode(physics)
        physics.forward()
        self.progress = self.lab.progress(physics)

    def get_reward(self, physics: Any) -> int:
        if self.progress is None:
            raise RuntimeError("get_reward before the episode was initialised")
        return self.progress.update(physics)

    def get_observation(self, physics: Any) -> collections.OrderedDict:
        return super().get_observation(physics)


class LabJointTask(_LabTaskMixin, BimanualViperXTask):
    """A lab task's joint scene (14-D joint targets)."""


class LabMocapTask(_LabTaskMixin, BimanualViperXEndEffectorTask):
    """A lab task's mocap scene (16-D mocap poses and grippers)."""
