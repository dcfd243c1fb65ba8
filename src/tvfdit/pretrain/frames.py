"""Pretraining frames: every task's scenes seen by every camera, with the renderer's per-pixel labels.

For each scene (a task and a seed from :data:`PRETRAIN_SEED_BASE` on, far from every evaluation and
recording seed) the scripted expert is run and its joint targets replayed; at random steps of that
replay each camera is drawn as it is (``posed = 0``), and again with the arm joints moved by a small
random offset (``posed = 1``: poses near the expert's, which a policy's own mistakes reach). Held
objects move with the replay, so frames show them in the hands.

With each image come its labels, as MuJoCo renders them: the segmentation (each pixel's geom mapped
to its kind, :mod:`tvfdit.pretrain.kinds`) and the depth (millimetres). Nothing else of the episode
is kept: no joint states, actions, rewards or success.

A frame set is a folder of shards, one compressed ``.npz`` per scene, each written atomically; a run
renders only the shards that are missing (``frames.json`` holds the settings, which a rerun must share).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.fsio import atomic_write, manifest_changes
from tvfdit.pretrain.kinds import KINDS, KINDS_VERSION, geom_kind_table
from tvfdit.sim.names import TASKS

# Pretraining scenes: seeds PRETRAIN_SEED_BASE + i, i < PRETRAIN_SEED_SPAN. The demonstrations are
# recorded from seed 0 up and evaluations run from 100_000 up (tests/pretrain checks the ranges apart).
PRETRAIN_SEED_BASE = 50_000_000
PRETRAIN_SEED_SPAN = 10_000_000
# held-out scenes (the probe's) start this far into the pretraining range: never a training scene
HELDOUT_OFFSET = 5_000_000
CAMERAS = ("top", "left_wrist", "right_wrist")
ARM_JOINTS = np.r_[0:6, 8:14]  # qpos indices of the 12 arm joints (6 per arm; 6-7, 14-15: fingers)


@dataclass(frozen=True)
class FrameSetConfig:
    """``scenes`` scenes of each task in ``tasks``, ``poses`` poses per scene, each drawn by every
    camera of ``cameras`` at ``image_size`` px (``scenes x len(tasks) x poses x len(cameras)`` frames).

    ``split``: ``train`` scenes from :data:`PRETRAIN_SEED_BASE`, ``heldout`` from base +
    :data:`HELDOUT_OFFSET`. ``perturbed``: the fraction of poses moved off the expert's by up to
    ``perturb_rad`` per arm joint (uniform). ``top_fovy``: each pose's top camera has a vertical field
    of view drawn uniformly from this range in degrees (the scene's is 78, the demo's 45), so the
    encoder sees the objects at the sizes the policies' cameras show them.
    """

    image_size: int = 112
    scenes: int = 16
    poses: int = 8
    tasks: tuple[str, ...] = TASKS
    cameras: tuple[str, ...] = CAMERAS
    split: str = "train"
    perturbed: float = 0.5
    perturb_rad: float = 0.2
    top_fovy: tuple[float, float] = (40.0, 80.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "top_fovy", tuple(float(v) for v in self.top_fovy))
        lo, hi = self.top_fovy if len(self.top_fovy) == 2 else (0.0, -1.0)
        if not (0 < lo <= hi < 180):
            raise ConfigError(f"FrameSetConfig.top_fovy={self.top_fovy} must be (low, high) degrees in (0, 180)")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.image_size < 16 or self.image_size % 16:
            raise ConfigError(f"FrameSetConfig.image_size={self.image_size} must be a multiple of 16")
        if not 1 <= self.scenes <= HELDOUT_OFFSET:
            raise ConfigError(f"FrameSetConfig.scenes={self.scenes} must be in [1, {HELDOUT_OFFSET}]")
        if self.poses < 1:
            raise ConfigError(f"FrameSetConfig.poses={self.poses} must be >= 1")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks:
            raise ConfigError(f"FrameSetConfig.tasks={list(self.tasks)}: choose from {list(TASKS)}")
        if not self.cameras or any(c not in CAMERAS for c in self.cameras):
            raise ConfigError(f"FrameSetConfig.cameras={list(self.cameras)}: choose from {list(CAMERAS)}")
        if self.split not in ("train", "heldout"):
            raise ConfigError(f"FrameSetConfig.split={self.split!r} must be 'train' or 'heldout'")
        if not 0.0 <= self.perturbed <= 1.0 or self.perturb_rad < 0:
            raise ConfigError("FrameSetConfig: perturbed must be in [0, 1] and perturb_rad >= 0")

    def seeds(self) -> range:
        """The scene seeds of this split (the same for every task)."""
        first = PRETRAIN_SEED_BASE + (HELDOUT_OFFSET if self.split == "heldout" else 0)
        return range(first, first + self.scenes)

    @property
    def frames(self) -> int:
        return self.scenes * len(self.tasks) * self.poses * len(self.cameras)

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "kinds_version": KINDS_VERSION}


def seed_ranges() -> dict[str, list[int]]:
    """``{"train": [first, end), "heldout": [first, end)}``: the widest seed ranges pretraining uses."""
    return {
        "train": [PRETRAIN_SEED_BASE, PRETRAIN_SEED_BASE + HELDOUT_OFFSET],
        "heldout": [PRETRAIN_SEED_BASE + HELDOUT_OFFSET, PRETRAIN_SEED_BASE + PRETRAIN_SEED_SPAN],
    }


def shard_path(root: Path, task: str, seed: int) -> Path:
    return root / f"{task}-{seed}.npz"


class LabelRenderer:
    """``render(physics) -> (rgb (C, S, S, 3) uint8, kinds (C, S, S) uint8, depth (C, S, S) uint16 mm)``
    for the cameras given, in the calling thread (one GL context: colour, segmentation, depth)."""

    def __init__(self, physics, cameras: tuple[str, ...], size: int) -> None:
        import mujoco

        model = physics.model.ptr
        vis = model.vis.global_
        vis.offheight, vis.offwidth = max(size, int(vis.offheight)), max(size, int(vis.offwidth))
        # the scene asks for a 4096 shadow map and 4x multisampling; load_physics turns them off
        model.vis.quality.shadowsize, model.vis.quality.offsamples = 0, 0
        self._mujoco = mujoco
        self.cameras, self.size = cameras, size
        self.table = geom_kind_table(model)
        self._renderer = mujoco.Renderer(model, height=size, width=size)

    def render(self, physics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        data, r = physics.data.ptr, self._renderer
        c, s = len(self.cameras), self.size
        rgb = np.empty((c, s, s, 3), np.uint8)
        kinds = np.empty((c, s, s), np.uint8)
        depth = np.empty((c, s, s), np.uint16)
        for i, cam in enumerate(self.cameras):
            r.update_scene(data, camera=cam)
            rgb[i] = r.render()
            r.enable_segmentation_rendering()
            seg = r.render()  # (S, S, 2) int32: object id, object type (-1: nothing)
            r.disable_segmentation_rendering()
            is_geom = seg[..., 1] == int(self._mujoco.mjtObj.mjOBJ_GEOM)
            kinds[i] = np.where(is_geom, self.table[np.clip(seg[..., 0], 0, None)], 0)
            r.enable_depth_rendering()
            d = r.render()  # (S, S) float32 metres
            r.disable_depth_rendering()
            depth[i] = np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)
        return rgb, kinds, depth

    def close(self) -> None:
        self._renderer.close()


def render_scene(cfg: FrameSetConfig, task: str, seed: int, expert=None, sim=None) -> dict[str, np.ndarray]:
    """One shard: ``cfg.poses`` poses of ``task``'s scene ``seed``, every camera of ``cfg``.

    Returns ``rgb`` (F, S, S, 3) uint8, ``kinds`` (F, S, S) uint8, ``depth`` (F, S, S) uint16 mm,
    ``camera`` (F,) uint8 (index in ``cfg.cameras``), ``posed`` (F,) uint8 (1: arm joints perturbed),
    ``step`` (F,) int32 (the replay's control step), ``fovy`` (F,) float32 (the camera's vertical
field of view, degrees), F = poses x cameras. ``expert`` / ``sim``: a
    :class:`~tvfdit.sim.expert.ScriptedExpert` and a camera-less ``AlohaSim`` of ``task`` to reuse.
    """
    from tvfdit.sim.aloha import AlohaSim, SimConfig
    from tvfdit.sim.expert import ScriptedExpert

    expert = expert or ScriptedExpert(task)
    own_sim = sim is None
    sim = sim or AlohaSim(SimConfig(task=task, cameras=()), seed=seed)
    actions, _ = expert.joint_trajectory(seed)
    rng = np.random.default_rng([seed, sum(map(ord, task)), 0x70726574])
    steps = np.sort(rng.choice(len(actions), size=min(cfg.poses, len(actions)), replace=False))
    steps = np.resize(steps, cfg.poses)  # a task shorter than cfg.poses steps repeats steps
    posed = rng.uniform(size=cfg.poses) < cfg.perturbed
    renderer = LabelRenderer(sim.physics, cfg.cameras, cfg.image_size)
    out: dict[str, list] = {k: [] for k in ("rgb", "kinds", "depth", "camera", "posed", "step", "fovy")}
    physics = sim.physics
    cam_ids = [physics.model.name2id(c, "camera") for c in cfg.cameras]
    fovy0 = physics.model.cam_fovy.copy()
    fovys = rng.uniform(*cfg.top_fovy, size=cfg.poses)
    try:
        sim.reset(seed)
        t = 0
        for k, step in enumerate(steps):
            while t < step:
                sim.act(actions[t])
                t += 1
            qpos, qvel = physics.data.qpos.copy(), physics.data.qvel.copy()
            if posed[k]:
                physics.data.qpos[ARM_JOINTS] += rng.uniform(
                    -cfg.perturb_rad, cfg.perturb_rad, len(ARM_JOINTS)
                )
                physics.forward()
            else:
                physics.forward()
            if "top" in cfg.cameras:
                physics.model.cam_fovy[cam_ids[cfg.cameras.index("top")]] = fovys[k]
            rgb, kinds, depth = renderer.render(physics)
            physics.data.qpos[:], physics.data.qvel[:] = qpos, qvel
            physics.forward()
            out["rgb"].append(rgb)
            out["kinds"].append(kinds)
            out["depth"].append(depth)
            n = len(cfg.cameras)
            out["camera"].append(np.arange(n, dtype=np.uint8))
            out["posed"].append(np.full(n, posed[k], np.uint8))
            out["step"].append(np.full(n, step, np.int32))
            out["fovy"].append(physics.model.cam_fovy[cam_ids].astype(np.float32))
    finally:
        physics.model.cam_fovy[:] = fovy0
        renderer.close()
        if own_sim:
            sim.close()
    return {k: np.concatenate(v) for k, v in out.items()}


def write_shard(path: Path, shard: dict[str, np.ndarray]) -> None:
    """Compressed ``.npz``, written atomically (a crash leaves no partial shard)."""
    atomic_write(path, lambda f: np.savez_compressed(f, **shard))


def render_frames(cfg: FrameSetConfig, root: str | Path, progress: bool = True) -> Path:
    """Render the frame set ``cfg`` into ``root``: only the shards not there yet. ``root/frames.json``
    keeps the settings; a folder made with other settings is refused (ConfigError naming them)."""
    from tqdm import tqdm

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    settings = json.loads(json.dumps({**cfg.to_dict(), "kinds": list(KINDS)}))  # tuples as JSON lists
    changed = manifest_changes(root / "frames.json", settings)
    if changed:
        raise ConfigError(
            f"{root}: a frame set with other settings is there ({sorted(changed)}); pass another folder "
            "or delete it"
        )
    todo = [(t, s) for t in cfg.tasks for s in cfg.seeds() if not shard_path(root, t, s).is_file()]
    bar = tqdm(total=len(cfg.tasks) * cfg.scenes, initial=len(cfg.tasks) * cfg.scenes - len(todo),
               desc=f"render {cfg.split} frames", unit="scene", disable=not progress)  # fmt: skip
    from tvfdit.sim.aloha import AlohaSim, SimConfig
    from tvfdit.sim.expert import ScriptedExpert

    for task in cfg.tasks:
        seeds = [s for t, s in todo if t == task]
        if not seeds:
            continue
        expert = ScriptedExpert(task)
        with AlohaSim(SimConfig(task=task, cameras=()), seed=seeds[0]) as sim:
            for seed in seeds:
                write_shard(shard_path(root, task, seed), render_scene(cfg, task, seed, expert, sim))
                bar.update(1)
    bar.close()
    return root


def load_frames(cfg: FrameSetConfig, root: str | Path) -> dict[str, np.ndarray]:
    """Every shard of ``cfg`` in ``root`` concatenated, with ``task`` (F,) uint8 (index in
    ``cfg.tasks``) and ``scene`` (F,) int64 (its seed) added."""
    root = Path(root)
    stored = json.loads((root / "frames.json").read_text()) if (root / "frames.json").is_file() else None
    if stored is None or {k: stored.get(k) for k in cfg.to_dict()} != json.loads(json.dumps(cfg.to_dict())):
        raise ConfigError(f"{root}: not a frame set of these settings; render it first (render_frames)")
    parts: dict[str, list] = {}
    for ti, task in enumerate(cfg.tasks):
        for seed in cfg.seeds():
            path = shard_path(root, task, seed)
            if not path.is_file():
                raise ConfigError(f"{path} is missing: render the frame set again (it resumes)")
            with np.load(path) as z:
                shard = {k: z[k] for k in z.files}
            n = len(shard["rgb"])
            shard["task"] = np.full(n, ti, np.uint8)
            shard["scene"] = np.full(n, seed, np.int64)
            for k, v in shard.items():
                parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}
