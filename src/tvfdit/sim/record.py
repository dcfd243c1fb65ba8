"""Record scripted demonstrations as a LeRobotDataset v3 (``tvfdit sim record``), resumably.

Seeds ``seed, seed + 1, ...`` are tried in order; the expert's episode for a seed is kept only if
its replay in the joint scene succeeds (reward stage 4), until ``episodes`` are kept. The
LeRobotDataset writer builds a dataset in one go (it cannot append), so finished episodes first go
to a staging folder next to the output, ``<out>.staging/``: one compressed ``.npz`` per kept seed
(images, state, action, rewards), a ``.failed`` marker per failed seed, each written atomically
(temporary file + rename), and ``manifest.json`` with the recording's settings. An interrupted
recording keeps them; ``resume=True`` skips the seeds already there (a different task, image size
or start seed is refused). A staged episode that is not whole (a truncated or damaged ``.npz``) is
logged and moved to ``rejected/`` in the staging folder (:func:`tvfdit.fsio.set_aside`), when a
resumed recording opens the folder or when the episode is read, and its seed is recorded again. Once
enough episodes are staged, the dataset is written to ``out`` and the staging folder is removed
(``keep_staging=True`` keeps it); episodes set aside are kept, moved to ``<out>.rejected/``.

Dataset: cameras ``observation.images.cam_high`` (top), ``observation.images.cam_left_wrist``,
``observation.images.cam_right_wrist`` (the data layer's ALOHA mapping), ``observation.state`` and
``action`` (14-D), 50 fps, the concise prompt as the episode task; ``meta/prompts.json`` holds the
three prompt variants and ``meta/info.json`` a ``tvfdit`` block (task, seeds, expert statistics).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.fsio import (
    REJECTED,
    ZIP_READ_ERRORS,
    atomic_write,
    manifest_changes,
    move_to,
    set_aside,
    sweep_leftovers,
    write_json,
    zip_damage,
)
from tvfdit.sim import prompts, scenes
from tvfdit.sim.aloha import CAMERAS
from tvfdit.sim.expert import ScriptedExpert, expert_version
from tvfdit.sim.meshes import VISUAL_MESH_MM, check_visual_mesh_mm

# sim camera -> dataset key (the data layer's ALOHA default, tvfdit.data.windows.ALOHA_CAMERAS)
CAMERA_KEYS = {
    "top": "observation.images.cam_high",
    "left_wrist": "observation.images.cam_left_wrist",
    "right_wrist": "observation.images.cam_right_wrist",
}
JOINT_NAMES = tuple(
    f"{side}_{j}"
    for side in ("left", "right")
    for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
)
FPS = 50
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecordConfig:
    """What to record: ``episodes`` successful demonstrations of ``task`` from seed ``seed`` on,
    square images of ``image_size`` px. ``max_attempts`` bounds the seeds tried (default 3x + 10)."""

    task: str
    episodes: int
    out: Path
    seed: int = 0
    image_size: int = 224
    cameras: tuple[str, ...] = CAMERAS
    max_attempts: int | None = None
    approach_noise: float = 0.0  # metres: the expert's first waypoint above an object is off by up to this
    fovy: tuple[tuple[str, float], ...] = ()  # (camera, degrees): fields of view other than the scene's
    visual_mesh_mm: float = VISUAL_MESH_MM  # the drawn meshes' grid (tvfdit.sim.meshes); 0: the originals

    def __post_init__(self) -> None:
        from tvfdit.sim.aloha import normalize_fovy

        scenes.task_spec(self.task)
        object.__setattr__(self, "fovy", normalize_fovy(self.fovy))
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.episodes < 1:
            raise ConfigError(f"RecordConfig.episodes={self.episodes} must be >= 1")
        if self.image_size < 8 or self.image_size % 2:
            raise ConfigError(f"RecordConfig.image_size={self.image_size} must be even and >= 8 (H.264)")
        if not 0 <= self.seed < 2**31:
            raise ConfigError(f"RecordConfig.seed={self.seed} must be in [0, 2**31)")
        if self.approach_noise < 0:
            raise ConfigError(f"RecordConfig.approach_noise={self.approach_noise} must be >= 0 (metres)")
        check_visual_mesh_mm(self.visual_mesh_mm, "RecordConfig.")
        unknown = [c for c in self.cameras if c not in CAMERA_KEYS]
        if unknown:
            raise ConfigError(f"RecordConfig.cameras: {unknown} have no dataset key; use {list(CAMERA_KEYS)}")

    @property
    def attempts(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 3 * self.episodes + 10

    @property
    def staging(self) -> Path:
        return self.out.with_name(self.out.name + ".staging")

    def manifest(self) -> dict[str, Any]:
        """The settings a resumed recording must share."""
        return {
            "task": self.task,
            "seed": self.seed,
            "image_size": self.image_size,
            "cameras": list(self.cameras),
            "approach_noise": self.approach_noise,
            "fovy": [list(p) for p in self.fovy],
            "visual_mesh_mm": self.visual_mesh_mm,
            "expert_version": expert_version(self.task),
        }


@dataclass
class RecordResult:
    """``kept_seeds``: the seeds in the dataset; ``failed_seeds``: seeds whose expert failed;
    ``recorded_seeds``: seeds run in this call (the rest came from the staging folder)."""

    out: Path
    kept_seeds: list[int] = field(default_factory=list)
    failed_seeds: list[int] = field(default_factory=list)
    recorded_seeds: list[int] = field(default_factory=list)

    @property
    def expert_success_rate(self) -> float:
        n = len(self.kept_seeds) + len(self.failed_seeds)
        return len(self.kept_seeds) / n if n else float("nan")


# ---------------------------------------------------------------------------------- staging


def _stage_path(staging: Path, seed: int, ok: bool) -> Path:
    return staging / (f"seed_{seed:08d}.npz" if ok else f"seed_{seed:08d}.failed")


def _open_staging(config: RecordConfig, resume: bool, overwrite: bool) -> dict[int, bool]:
    """Create (or, resuming, check) the staging folder; returns the seeds already done -> kept?"""
    from tvfdit.data.lerobot_v3_write import check_output

    staging, manifest = config.staging, config.manifest()
    # before any seed is recorded: an --out the writer would refuse to replace ends the run now
    check_output(config.out, overwrite=overwrite, inputs=[staging])
    if staging.exists() and not resume:
        if not overwrite:
            raise FileExistsError(
                f"{staging} holds an unfinished recording; pass resume (--resume) to continue it or "
                "overwrite (--overwrite) to start again"
            )
        shutil.rmtree(staging)
    staging.mkdir(parents=True, exist_ok=True)
    diff = manifest_changes(staging / "manifest.json", manifest)
    if diff:
        raise ValueError(
            f"cannot resume {staging}: it was recorded with other settings {diff} (staged, asked); "
            "use the same options or --overwrite"
        )
    sweep_leftovers(staging)  # the temporary files of a killed recording's workers
    entries = ["action.npy", "state.npy", "reward.npy", *(f"image.{c}.npy" for c in config.cameras)]
    done: dict[int, bool] = {}
    for p in sorted(staging.iterdir()):
        if p.name.startswith("seed_") and p.suffix in (".npz", ".failed"):
            why = zip_damage(p, entries) if p.suffix == ".npz" else None
            if why is not None:
                set_aside(p, why)  # its seed is recorded again
                continue
            done[int(p.stem.split("_")[1])] = p.suffix == ".npz"
    return done


def _savez_fast(f: Any, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` at zlib level 1: the same ``.npz`` (``np.load`` reads it), about 3x
    faster to write than the default level for rendered frames, about 10% larger."""
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, array in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as entry:
                np.lib.format.write_array(entry, np.asanyarray(array), allow_pickle=False)


def _stage_episode(staging: Path, ep: Any) -> None:
    arrays = {"action": ep.actions, "state": ep.states, "reward": ep.rewards}
    arrays.update({f"image.{c}": v for c, v in ep.images.items()})
    atomic_write(_stage_path(staging, ep.seed, True), lambda f: _savez_fast(f, arrays))


class _DamagedEpisode(Exception):
    """A staged episode could not be read; it has been set aside."""

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.seed = seed


def _load_staged(staging: Path, seed: int) -> dict[str, np.ndarray]:
    """The staged episode of ``seed``; :class:`_DamagedEpisode` once a damaged one is set aside."""
    path = _stage_path(staging, seed, True)
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except ZIP_READ_ERRORS as e:
        set_aside(path, f"unreadable: {type(e).__name__}: {e}")
        raise _DamagedEpisode(seed) from e


# ---------------------------------------------------------------------------------- recording


class _SeedRecorder:
    """Runs the expert for one seed and stages the result; owns its sims (one per process)."""

    def __init__(self, config: RecordConfig) -> None:
        from tvfdit.sim.aloha import AlohaSim, SimConfig

        size = (config.image_size, config.image_size)
        self.config = config
        self.sim = AlohaSim(
            SimConfig(
                task=config.task,
                cameras=config.cameras,
                image_size=size,
                fovy=config.fovy,
                visual_mesh_mm=config.visual_mesh_mm,
            )
        )
        self.blind = AlohaSim(SimConfig(task=config.task, cameras=()))
        self.expert = ScriptedExpert(config.task, config.approach_noise)

    def __call__(self, seed: int) -> bool:
        ep = self.expert.episode(seed, self.blind)  # cheap: no rendering for the seeds that fail
        if ep.success:  # the sim is deterministic: the same replay again, with the cameras
            ep = self.expert.replay(seed, ep.actions, ep.mocap_max_reward, self.sim)
        if ep.success:
            _stage_episode(self.config.staging, ep)
        else:
            atomic_write(_stage_path(self.config.staging, seed, False), b"")
        return bool(ep.success)

    def close(self) -> None:
        for s in (self.sim, self.blind):
            s.close()


_WORKER: _SeedRecorder | None = None


def _worker_init(config: RecordConfig) -> None:
    global _WORKER
    # one software-GL renderer per process: rasterise in the calling thread (Mesa llvmpipe's own
    # threads would compete with the other workers for the same cores)
    os.environ.setdefault("LP_NUM_THREADS", "0")
    _WORKER = _SeedRecorder(config)


def _worker_record(seed: int) -> tuple[int, bool]:
    assert _WORKER is not None
    return seed, _WORKER(seed)


def record_dataset(
    config: RecordConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    keep_staging: bool = False,
    progress: bool = True,
    on_episode: Callable[[int, bool], None] | None = None,
    workers: int = 1,
) -> RecordResult:
    """Record ``config.episodes`` successful expert demonstrations and write the dataset.

    ``workers`` > 1 records that many seeds at once in worker processes (each with its own sims and
    renderer); the dataset is the same as with one: the first ``episodes`` successful seeds in order.
    ``on_episode(seed, kept)`` is called after each seed is staged (a hook for progress or tests).
    """
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1")
    fresh = not config.staging.exists() or (overwrite and not resume)
    done = _open_staging(config, resume, overwrite)
    try:
        return _record(config, done, keep_staging, progress, on_episode, workers)
    except BaseException:
        # a recording that fails before its first seed (a camera the scene lacks, an interrupt while
        # the sims load) leaves no staging folder behind that a later call would have to --overwrite
        staged = config.staging.is_dir() and any(p.name.startswith("seed_") for p in config.staging.iterdir())
        if fresh and not staged:
            shutil.rmtree(config.staging, ignore_errors=True)
        raise


def _record(
    config: RecordConfig,
    done: dict[int, bool],
    keep_staging: bool,
    progress: bool,
    on_episode: Callable[[int, bool], None] | None,
    workers: int,
) -> RecordResult:
    result = RecordResult(out=config.out)
    seeds = range(config.seed, config.seed + config.attempts)
    while True:
        _record_seeds(config, done, result, progress, on_episode, workers)
        kept = sorted(s for s in seeds if done.get(s))[: config.episodes]
        result.kept_seeds = kept
        result.failed_seeds = sorted(
            s for s in seeds if s in done and not done[s] and s < (kept[-1] if kept else 0)
        )
        if len(kept) < config.episodes:
            raise RuntimeError(
                f"the {config.task} expert succeeded on {len(kept)} of {len(done)} seeds, fewer than the "
                f"{config.episodes} episodes asked; raise max_attempts or ask for fewer episodes "
                f"(the staged episodes in {config.staging} are kept for --resume)"
            )
        try:
            _write_dataset(config, result, progress)
            break
        except _DamagedEpisode as e:  # set aside: record its seed again
            del done[e.seed]
    if not keep_staging:
        _keep_rejected(config)
        shutil.rmtree(config.staging)
    return result


def _keep_rejected(config: RecordConfig) -> None:
    """Move the episodes set aside in the staging folder to ``<out>.rejected/`` (never deleted)."""
    rejected = config.staging / REJECTED
    if not rejected.is_dir():
        return
    dest = config.out.with_name(f"{config.out.name}.{REJECTED}")
    for p in sorted(rejected.iterdir()):
        log.warning("kept %s, set aside as damaged, as %s", p.name, move_to(p, dest))


def _record_seeds(
    config: RecordConfig,
    done: dict[int, bool],
    result: RecordResult,
    progress: bool,
    on_episode: Callable[[int, bool], None] | None,
    workers: int,
) -> None:
    """Run the seeds not yet ``done`` in order until ``config.episodes`` are kept or the seeds run out."""
    from tqdm import tqdm

    seeds = range(config.seed, config.seed + config.attempts)
    kept = [s for s in seeds if done.get(s)]
    bar = tqdm(total=config.episodes, initial=min(len(kept), config.episodes), desc=f"record {config.task}",
               unit="ep", disable=not progress)  # fmt: skip

    def n_kept() -> int:
        return sum(done.get(s, False) for s in seeds)

    def finished(seed: int, ok: bool) -> None:
        done[seed] = ok
        result.recorded_seeds.append(seed)
        bar.update(int(ok))
        bar.set_postfix(expert_success=f"{sum(done.values())}/{len(done)}")
        if on_episode is not None:
            on_episode(seed, ok)

    todo = (s for s in seeds if s not in done)
    try:
        if workers == 1:
            recorder: _SeedRecorder | None = None
            try:
                for seed in todo:
                    if n_kept() >= config.episodes:
                        break
                    recorder = recorder or _SeedRecorder(config)
                    finished(seed, recorder(seed))
            finally:
                if recorder is not None:
                    recorder.close()
        else:
            _record_parallel(config, todo, n_kept, finished, workers)
    finally:
        bar.close()


def _record_parallel(
    config: RecordConfig,
    todo: Iterator[int],
    n_kept: Callable[[], int],
    finished: Callable[[int, bool], None],
    workers: int,
) -> None:
    """Keep ``workers`` seeds in flight, in seed order, until enough have succeeded (spawned processes:
    a GL context does not survive a fork)."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(config,)) as pool:
        flying: set = set()
        try:
            while True:
                while len(flying) < workers and n_kept() + len(flying) < config.episodes:
                    seed = next(todo, None)
                    if seed is None:
                        break
                    flying.add(pool.submit(_worker_record, seed))
                if not flying:
                    return
                ready, flying = wait(flying, return_when=FIRST_COMPLETED)
                for fut in sorted(ready, key=lambda f: f.result()[0]):
                    finished(*fut.result())
        except BaseException:
            for fut in flying:
                fut.cancel()
            raise


def _write_dataset(config: RecordConfig, result: RecordResult, progress: bool) -> None:
    from tqdm import tqdm

    from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature

    size = config.image_size
    features = {CAMERA_KEYS[c]: video_feature(size, size) for c in config.cameras}
    features["observation.state"] = vector_feature(14, JOINT_NAMES)
    features["action"] = vector_feature(14, JOINT_NAMES)
    with LeRobotV3Writer(
        config.out, fps=FPS, features=features, robot_type="aloha", overwrite=True, inputs=[config.staging]
    ) as w:
        for seed in tqdm(result.kept_seeds, desc="write dataset", unit="ep", disable=not progress):
            staged = _load_staged(config.staging, seed)
            data = {CAMERA_KEYS[c]: staged[f"image.{c}"] for c in config.cameras}
            data["observation.state"] = staged["state"]
            data["action"] = staged["action"]
            w.add_episode(data, task=prompts.episode_task(config.task, seed))
    meta = config.out / "meta"
    prompt_meta = prompts.prompts_json(config.task, result.kept_seeds)
    (config.out / prompts.PROMPTS_FILE).write_text(json.dumps(prompt_meta, indent=2))
    info = json.loads((meta / "info.json").read_text())
    info["tvfdit"] = {
        "source": "tvfdit sim record",
        "record_config": {**asdict(config), "out": str(config.out)},
        "episode_seeds": result.kept_seeds,
        "expert_failed_seeds": result.failed_seeds,
        "expert_success_rate": result.expert_success_rate,
        "prompts": prompt_meta["variants"],
        "prompts_file": prompts.PROMPTS_FILE,
    }
    write_json(meta / "info.json", info, indent=4)  # rewritten in place: whole or not at all
