"""The simulated ALOHA robot: the runtime's robot protocol (observe / act / reset) on a MuJoCo scene.

::

    sim = AlohaSim(SimConfig(task="transfer_cube", image_size=(224, 224)))
    sim.reset(seed=3)                      # the seed fixes the object poses
    obs = sim.observe()                    # {"images": {cam: uint8 (H, W, 3)}, "qpos": float32 (14,), "tick": 0}
    sim.act(action)                        # float32 (14,) joint targets, grippers 0 closed .. 1 open
    sim.reward, sim.max_reward, sim.success

``act`` advances the physics by one control period (20 ms, 10 physics steps). The actions go to
the position actuators as they are: the gym action space that gym-aloha declares (Box(-1, 1)) is
wrong for this scene, so nothing is clipped to it; MuJoCo clamps each target to its actuator range.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.runtime.robot import RobotDescription, aloha_description
from tvfdit.sim import scenes
from tvfdit.sim.meshes import VISUAL_MESH_MM, check_visual_mesh_mm
from tvfdit.sim.render import CameraRenderer, set_camera_fovy

CAMERAS = ("top", "left_wrist", "right_wrist")
ACTION_DIM = 14


@dataclass(frozen=True)
class SimConfig:
    """A simulated ALOHA: which task, which cameras at which size.

    ``cameras`` may name any camera of the scene (``top``, ``left_wrist``, ``right_wrist``,
    ``angle``, ``front_close``, ``left_pillar``, ``right_pillar``); ``()`` renders nothing.
    ``fovy``: ``(camera, degrees)`` pairs (or a dict) that replace the scene's vertical field of view
    of those cameras; a camera keeps its field of view in every image it renders, so a dataset and
    the evaluation of a policy trained on it must use the same (``tvfdit sim record`` stores it).
    ``render_threads``: ``None`` draws each camera on a thread of its own when the machine has more
    than one core, ``0`` draws them all in the calling thread (the images are the same either way;
    :mod:`tvfdit.sim.render`). ``visual_mesh_mm``: the arms are drawn with their meshes' vertices
    merged on a grid of this many millimetres, 0 draws the scene's own meshes (the physics is the
    same; the images differ slightly, so record and evaluate with the same value:
    :mod:`tvfdit.sim.meshes`).
    """

    task: str = "transfer_cube"
    cameras: tuple[str, ...] = CAMERAS
    image_size: tuple[int, int] = (224, 224)
    fovy: tuple[tuple[str, float], ...] = ()
    render_threads: int | None = None
    visual_mesh_mm: float = VISUAL_MESH_MM

    def __post_init__(self) -> None:
        scenes.task_spec(self.task)  # raises on an unknown task
        check_visual_mesh_mm(self.visual_mesh_mm, "SimConfig.")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ConfigError(f"SimConfig.image_size={self.image_size} must be (H, W) with H, W >= 1")
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"SimConfig.cameras={self.cameras} names a camera twice")
        object.__setattr__(self, "fovy", normalize_fovy(self.fovy))

    @property
    def episode_len(self) -> int:
        """Control steps of one scripted demonstration of the task (400 = 8 s)."""
        return scenes.task_spec(self.task).episode_len


def normalize_fovy(
    fovy: Mapping[str, float] | Iterable[Sequence[Any]] | None,
) -> tuple[tuple[str, float], ...]:
    """``{camera: degrees}`` or ``[(camera, degrees), ...]`` -> sorted ``((camera, degrees), ...)``,
    each field of view in (0, 180) degrees."""
    items = list(fovy.items()) if isinstance(fovy, Mapping) else [tuple(p) for p in fovy or ()]
    out: dict[str, float] = {}
    for pair in items:
        if len(pair) != 2:
            raise ValueError(f"fovy entry {pair!r}: give (camera, degrees)")
        cam, deg = str(pair[0]), float(pair[1])
        if cam in out:
            raise ValueError(f"fovy names camera {cam!r} twice")
        if not 0.0 < deg < 180.0:
            raise ValueError(f"fovy of camera {cam!r} is {deg} degrees; it must be in (0, 180)")
        out[cam] = deg
    return tuple(sorted(out.items()))


def parse_fovy(text: str | None) -> tuple[tuple[str, float], ...]:
    """``"top=45,angle=60"`` (the command-line form) -> ``(("angle", 60.0), ("top", 45.0))``."""
    if not text:
        return ()
    pairs = []
    for part in text.split(","):
        cam, sep, deg = part.partition("=")
        try:
            pairs.append((cam.strip(), float(deg)))
        except ValueError:
            sep = ""
        if not sep or not cam.strip():
            raise ValueError(f"--fovy {text!r}: write CAMERA=DEGREES[,CAMERA=DEGREES...], e.g. top=45")
    return normalize_fovy(pairs)


class AlohaSim:
    """The joint-controlled ALOHA scene of a task, as a robot (:class:`tvfdit.runtime.robot.Robot`).

    ``reset(seed)`` places the objects as :func:`tvfdit.sim.scenes.object_poses` says for that seed
    (``None`` draws a seed, kept in :attr:`seed`). Images are rendered on the first ``observe`` of
    a tick, only for the configured cameras. :attr:`reward` is the task's reward stage (0..4) after
    the last ``act``; :attr:`max_reward` the highest of the episode; :attr:`success` is
    ``max_reward == 4``.
    """

    def __init__(self, config: SimConfig | None = None, seed: int | None = 0) -> None:
        self.config = config or SimConfig()
        self.description: RobotDescription = aloha_description(
            cameras=self.config.cameras, image_size=self.config.image_size, control_hz=1.0 / scenes.CONTROL_DT
        )
        self.env = scenes.make_environment(
            self.config.task, mocap=False, visual_mesh_mm=self.config.visual_mesh_mm
        )
        self.physics = self.env.physics
        self.spec = scenes.task_spec(self.config.task)
        set_camera_fovy(self.physics, dict(self.config.fovy))
        self._renderer = (
            CameraRenderer(
                self.physics, self.config.cameras, self.config.image_size, self.config.render_threads
            )
            if self.config.cameras
            else None
        )
        self.reset(seed)

    # ------------------------------------------------------------------ the robot protocol
    def reset(self, seed: int | None = None) -> None:
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        self.seed = int(seed)
        self.initial_poses = scenes.object_poses(self.config.task, self.seed)
        self.env.task.poses = self.initial_poses
        self._qpos = self.env.reset().observation["qpos"]
        self.tick, self.reward, self.max_reward = 0, 0, 0
        self._captures = 0  # observations taken: each is a new sample of the simulated sensors
        self._images: tuple[int, dict[str, np.ndarray]] | None = None

    def observe(self) -> dict[str, Any]:
        """``{"images": {camera: uint8 (H, W, 3)}, "qpos": float32 (14,), "tick": int}``; ``tick``
        numbers the observations (each is a new sample, also between two steps, as a real arm's sensors
        report while it stands still), not the simulated steps (:attr:`tick`)."""
        self._captures += 1
        return {"images": self.render(), "qpos": self._qpos.astype(np.float32), "tick": self._captures}

    def act(self, action: np.ndarray) -> None:
        """Send 14 joint targets (left 6 joints, left gripper, right 6, right gripper) and step 20 ms."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"AlohaSim.act takes a ({ACTION_DIM},) joint-target vector, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"AlohaSim.act got a non-finite action {a.tolist()}")
        step = self.env.step(a)
        self._qpos = step.observation["qpos"]
        self.reward = int(step.reward)
        self.max_reward = max(self.max_reward, self.reward)
        self.tick += 1

    def stop(self) -> None:
        """Nothing to do: the simulated arms keep their last joint targets until the next act()."""

    # ------------------------------------------------------------------ beyond the protocol
    @property
    def success(self) -> bool:
        return self.max_reward >= self.spec.max_reward

    @property
    def stage_names(self) -> tuple[str, ...]:
        """Names of reward stages 1 .. max (the task's :attr:`~tvfdit.sim.scenes.TaskSpec.stages`)."""
        return self.spec.stages

    def task_metrics(self) -> dict[str, float]:
        """The episode's task figures so far (a lab task's, e.g. the transferred fraction); {} for the
        generic tasks."""
        progress = getattr(self.env.task, "progress", None)
        return dict(progress.metrics()) if progress is not None else {}

    def failure_cause(self) -> str | None:
        """Why the episode has not succeeded (so far): a task-specific cause if the task saw one
        (a knocked-over tube), else the stage it stopped before; ``None`` once it succeeded."""
        if self.success:
            return None
        progress = getattr(self.env.task, "progress", None)
        cause = progress.failure() if progress is not None else None
        return (
            cause
            or f"stopped before stage {self.max_reward + 1} ({self.spec.stage_name(self.max_reward + 1)})"
        )

    def render(self) -> dict[str, np.ndarray]:
        """The configured cameras' images of the current state (rendered once per tick)."""
        if self._renderer is None:
            return {}
        if self._images is None or self._images[0] != self.tick:
            self._images = (self.tick, self._renderer.render(self.physics))
        return self._images[1]

    @property
    def render_threads(self) -> int:
        """Drawing threads in use (0: the calling thread draws, or nothing is rendered)."""
        return self._renderer.threads if self._renderer is not None else 0

    @property
    def qpos(self) -> np.ndarray:
        """float32 (14,): joint positions, grippers normalised 0 closed .. 1 open."""
        return self._qpos.astype(np.float32)

    def object_pose(self, name: str) -> np.ndarray:
        """Current pose (x, y, z, qw, qx, qy, qz) of a movable object, by its free joint's name
        (:attr:`object_names`)."""
        jid = self.physics.model.name2id(self._object_joint(name), "joint")
        adr = self.physics.model.jnt_qposadr[jid]
        return self.physics.data.qpos[adr : adr + 7].copy()

    def set_object_pose(self, name: str, pose: np.ndarray) -> None:
        """Move an object mid-episode (a disturbance test); its velocity is zeroed."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (7,):
            raise ValueError(f"set_object_pose takes (x, y, z, qw, qx, qy, qz), got shape {pose.shape}")
        scenes.set_object_poses(self.physics, {self._object_joint(name): pose})
        self.physics.forward()
        self._images = None

    def grasp_points(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per hand, the point between its fingers (3,) and the unit axis along which they close (3,)."""
        xpos = self.physics.named.data.xpos
        out = {}
        for side in ("left", "right"):
            a, b = xpos[f"vx300s_{side}/left_finger_link"], xpos[f"vx300s_{side}/right_finger_link"]
            axis = b - a
            out[side] = ((a + b) / 2, axis / max(float(np.linalg.norm(axis)), 1e-9))
        return out

    def rotate_object(self, name: str, degrees: float, held_within: float = 0.1) -> str:
        """Turn an object by ``degrees`` mid-episode (the paper's Fig. 6 disturbance); its velocity is
        zeroed. An object within ``held_within`` m of a hand's grasp point turns in that hand's grip,
        about the axis along which the fingers close through the point between them (as a person
        tilting a held tube does); any other object turns about the vertical through its centre.
        Returns which (``"left hand"``, ``"right hand"`` or ``"vertical"``)."""
        import mujoco

        pose = self.object_pose(name)
        pivot, axis, about = pose[:3].copy(), np.array([0.0, 0.0, 1.0]), "vertical"
        held = {
            s: g for s, g in self.grasp_points().items() if np.linalg.norm(g[0] - pose[:3]) <= held_within
        }
        if held:
            side = min(held, key=lambda s: float(np.linalg.norm(held[s][0] - pose[:3])))
            (pivot, axis), about = held[side], f"{side} hand"
        turn = np.empty(4)
        mujoco.mju_axisAngle2Quat(turn, axis, np.deg2rad(degrees))
        moved, q = np.empty(3), np.empty(4)
        mujoco.mju_rotVecQuat(moved, pose[:3] - pivot, turn)
        mujoco.mju_mulQuat(q, turn, pose[3:])
        self.set_object_pose(name, np.concatenate([pivot + moved, q / np.linalg.norm(q)]))
        return about

    @property
    def object_names(self) -> tuple[str, ...]:
        return scenes.task_spec(self.config.task).objects

    def end_effector_positions(self) -> dict[str, np.ndarray]:
        """World positions (3,) of the left and right gripper links (for 3-D end-effector paths)."""
        xpos = self.physics.named.data.xpos
        return {side: xpos[f"vx300s_{side}/gripper_link"].copy() for side in ("left", "right")}

    def _object_joint(self, name: str) -> str:
        if name not in self.object_names:
            raise ValueError(f"{self.config.task} has objects {list(self.object_names)}, not {name!r}")
        return name

    def close(self) -> None:
        """Free the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> AlohaSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_sim(
    task: str,
    seed: int | None = 0,
    image_size: int | tuple[int, int] = 224,
    cameras: tuple[str, ...] = CAMERAS,
    fovy: Mapping[str, float] | Iterable[Sequence[Any]] | None = None,
    visual_mesh_mm: float = VISUAL_MESH_MM,
) -> AlohaSim:
    """An :class:`AlohaSim` for ``task`` reset to ``seed``; ``image_size`` is square if an int;
    ``fovy`` and ``visual_mesh_mm`` as in :class:`SimConfig`."""
    size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    cfg = SimConfig(
        task=task, cameras=cameras, image_size=size, fovy=fovy or (), visual_mesh_mm=visual_mesh_mm
    )
    return AlohaSim(cfg, seed=seed)
