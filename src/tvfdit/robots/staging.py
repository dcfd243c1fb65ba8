"""The recorder's staging folder: kept episodes, each one ``.npz`` written whole or not at all, and
the LeRobotDataset v3 built from them (:mod:`tvfdit.robots.recorder`).

``<dataset>.staging/`` holds ``manifest.json`` (robot, fps, joints, cameras, image size: what a rerun
must share to append) and ``episode_NNNNNN.npz`` per kept episode: ``state`` and ``action`` (L, A)
float32, ``image.<camera>`` (L, H, W, 3) uint8, ``t`` and ``period_error`` (L,) seconds, ``task`` and
``timing`` (JSON) strings. Each is written to a temporary name and renamed
(:func:`tvfdit.fsio.atomic_write`). A staged episode that is not whole (a truncated or damaged
``.npz``: a disk fault, a bad copy) is logged and moved to ``rejected/`` in the staging folder
(:func:`tvfdit.fsio.set_aside`), when the staging folder is opened or when the episode is read, and
the recording goes on without it.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from tvfdit.config import ConfigError
from tvfdit.fsio import (
    REJECTED,
    ZIP_READ_ERRORS,
    atomic_write,
    manifest_changes,
    set_aside,
    sweep_leftovers,
    write_json,
    zip_damage,
)
from tvfdit.runtime.robot import RobotDescription

# policy camera -> dataset key: the data layer's mapping (tvfdit.data.windows.ALOHA_CAMERAS)
CAMERA_KEYS = {
    "top": "observation.images.cam_high",
    "left_wrist": "observation.images.cam_left_wrist",
    "right_wrist": "observation.images.cam_right_wrist",
}
STAGING_VERSION = 1


def manifest(d: RobotDescription, fps: float) -> dict[str, Any]:
    return {
        "version": STAGING_VERSION,
        "robot": d.name,
        "fps": fps,
        "joint_names": list(d.joint_names),
        "cameras": list(d.cameras),
        "image_size": list(d.image_size),
    }


def open_staging(dataset: Path, staging: Path, manifest: dict[str, Any]) -> list[int]:
    """Create or reopen ``staging`` for ``dataset``; the episode indices staged already (sorted)."""
    from tvfdit.data.lerobot_v3_write import check_output

    if dataset.exists() and any(dataset.iterdir()) and not staging.is_dir():
        raise FileExistsError(
            f"{dataset} holds a dataset but not its staging folder {staging.name}, the episodes a "
            "rerun appends to (an encoded dataset cannot be appended to); choose another --dataset"
        )
    check_output(dataset, overwrite=True, inputs=[staging])
    staging.mkdir(parents=True, exist_ok=True)
    diff = manifest_changes(staging / "manifest.json", manifest)
    if diff:
        raise ConfigError(
            f"cannot append to {dataset}: it was recorded with other settings {diff} "
            "(staged, now); record with the same robot config or into another --dataset"
        )
    sweep_leftovers(staging)  # the temporary files of a killed run's staging threads
    entries = [*_ENTRIES, *(f"image.{c}.npy" for c in manifest["cameras"])]
    for i in staged_episodes(staging):
        path = _episode_path(staging, i)
        why = zip_damage(path, entries)
        if why is not None:
            set_aside(path, why)
    return staged_episodes(staging)


def staged_episodes(staging: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in staging.glob("episode_*.npz"))


def holds_episodes(staging: Path) -> bool:
    """Whether ``staging`` holds staged episodes, or damaged ones set aside (never deleted)."""
    return any(staging.glob("episode_*")) or (staging / REJECTED).exists()


_ENTRIES = ("state.npy", "action.npy", "t.npy", "period_error.npy", "task.npy", "timing.npy")


def _episode_path(staging: Path, index: int) -> Path:
    return staging / f"episode_{index:06d}.npz"


def _write_npy(entry: Any, value: np.ndarray | list[np.ndarray]) -> None:
    """One ``.npy`` entry; a list of equal frames is written as their stack, frame by frame (no copy
    of the whole episode in memory, and zlib, which releases the GIL, does most of the work)."""
    if not isinstance(value, list):
        np.lib.format.write_array(entry, np.asanyarray(value), allow_pickle=False)
        return
    first = value[0]
    header = {"descr": np.lib.format.dtype_to_descr(first.dtype), "fortran_order": False,
              "shape": (len(value), *first.shape)}  # fmt: skip
    np.lib.format.write_array_header_2_0(entry, header)
    for frame in value:
        entry.write(np.ascontiguousarray(frame, dtype=first.dtype).data)


def _savez_fast(f: Any, arrays: dict[str, np.ndarray | list[np.ndarray]]) -> None:
    """An ``.npz`` at zlib level 1 (``np.load`` reads it): ~3x faster to write than the default."""
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, value in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as entry:
                _write_npy(entry, value)


def stage_episode(staging: Path, index: int, arrays: dict[str, np.ndarray | list[np.ndarray]]) -> Path:
    """Write episode ``index`` whole or not at all (atomic); ``image.*`` may be lists of frames."""
    path = _episode_path(staging, index)
    atomic_write(path, lambda f: _savez_fast(f, arrays))
    return path


def write_dataset(dataset: Path, staging: Path, description: RobotDescription, fps: int) -> int:
    """Build ``dataset`` from every episode in ``staging`` (replacing the one there); returns their number.
    A dataset already built from exactly these episodes is left as it is (no re-encoding)."""
    from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature

    indices = staged_episodes(staging)
    if not indices or _built_from(dataset) == indices:
        return len(indices)
    h, w = description.image_size
    a = description.action_dim
    features = {CAMERA_KEYS[c]: video_feature(h, w) for c in description.cameras}
    features["observation.state"] = vector_feature(a, description.joint_names)
    features["action"] = vector_feature(a, description.joint_names)
    timing = []
    with LeRobotV3Writer(
        dataset, fps=fps, features=features, robot_type=description.name, overwrite=True,
        inputs=[staging],
    ) as writer:  # fmt: skip
        for i in list(indices):
            path = _episode_path(staging, i)
            try:
                with np.load(path, allow_pickle=False) as f:
                    data = {CAMERA_KEYS[c]: f[f"image.{c}"] for c in description.cameras}
                    data["observation.state"] = f["state"]
                    data["action"] = f["action"]
                    task, times = str(f["task"]), json.loads(str(f["timing"]))
            except ZIP_READ_ERRORS as e:  # read before it is added: the dataset goes on without it
                set_aside(path, f"unreadable: {type(e).__name__}: {e}")
                indices.remove(i)
                continue
            writer.add_episode(data, task=task)
            timing.append(times)
    info_path = dataset / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["tvfdit"] = {
        "source": "tvfdit record",
        "staging": staging.name,
        "staged": indices,
        "episodes": timing,
    }
    write_json(info_path, info, indent=4)
    return len(indices)


def _built_from(dataset: Path) -> list[int] | None:
    """The staged episodes ``dataset`` was built from (its ``meta/info.json``), None if unknown."""
    try:
        return json.loads((dataset / "meta" / "info.json").read_text())["tvfdit"]["staged"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
