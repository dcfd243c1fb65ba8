"""LeRobotDataset v3.0 layout: paths, feature schemas and parquet metadata, as lerobot 0.6 writes them.

::

    meta/info.json                 codebase_version "v3.0", fps, features, path templates, totals
    meta/stats.json                {feature: {min, max, mean, std, count, q01, q10, q50, q90, q99}}
    meta/tasks.parquet             task_index int64, task string (pandas index "task")
    meta/episodes/chunk-XXX/file-XXX.parquet   one row per episode: length, tasks, file indices,
                                   dataset_from/to_index, videos/<cam>/from/to_timestamp, stats/<f>/<s>
    data/chunk-XXX/file-XXX.parquet            one row per frame, one row group per episode
    videos/<camera>/chunk-XXX/file-XXX.mp4     several episodes back to back
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tvfdit.data.errors import DatasetFormatError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH, STATS_PATH, TASKS_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"

# Per-frame bookkeeping columns every v3 dataset has, in lerobot's order after the user features.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# ALOHA joint order: left 6 joints + gripper, right 6 joints + gripper.
ALOHA_MOTORS: tuple[str, ...] = tuple(
    f"{side}_{j}"
    for side in ("left", "right")
    for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
)


_DAMAGED = "the file is truncated or corrupt: re-download or re-convert the dataset"


def read_json(path: Path) -> Any:
    """The JSON in ``path``; :class:`DatasetFormatError` naming the file if it does not parse."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetFormatError(f"{path} is not valid JSON ({e}); {_DAMAGED}") from e


def read_parquet(path: Path, columns: Sequence[str] | None = None) -> pa.Table:
    """``path`` read as a parquet table; :class:`DatasetFormatError` naming the file if it cannot be."""
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise DatasetFormatError(
            f"{path} cannot be read as parquet ({type(e).__name__}: {e}); {_DAMAGED}"
        ) from e


def read_parquet_schema(path: Path) -> pa.Schema:
    """The schema of the parquet file ``path`` (:class:`DatasetFormatError` as :func:`read_parquet`)."""
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError) as e:
        raise DatasetFormatError(
            f"{path} cannot be read as parquet ({type(e).__name__}: {e}); {_DAMAGED}"
        ) from e


def path_in_root(root: Path, template: str, **fields: Any) -> Path:
    """``root / template.format(**fields)``, refused (:class:`DatasetFormatError`) if it lies outside
    ``root``: an absolute path or ``..`` in a ``data_path``/``video_path`` of ``meta/info.json`` would
    make a dataset read (and a cache sign) files that are not its own. The check is on the path as
    written, so symlinks inside the root (a hub snapshot's links into its blob store) are fine."""
    rel = template.format(**fields)
    if not Path(os.path.abspath(root / rel)).is_relative_to(os.path.abspath(root)):
        raise DatasetFormatError(
            f"{root / INFO_PATH}: the path template {template!r} gives {rel!r}, which lies outside the "
            f"dataset root {root}. Every file of a dataset must lie inside its root: fix the template "
            f"(lerobot writes {DATA_PATH!r} and {VIDEO_PATH!r})."
        )
    return root / rel


def chunk_file(n: int, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """``(chunk_index, file_index)`` of the ``n``-th file written (lerobot rolls over at chunks_size)."""
    return n // chunks_size, n % chunks_size


def is_video(feature: Mapping[str, Any]) -> bool:
    return feature.get("dtype") == "video"


def is_numeric(feature: Mapping[str, Any]) -> bool:
    """A per-frame number or vector column (not video, image or string)."""
    return feature.get("dtype") not in ("video", "image", "string")


def arrow_type(feature: Mapping[str, Any]) -> pa.DataType:
    """The parquet column type of a non-video feature: scalar for shape [1], fixed-size list for (D,)."""
    dtype, shape = feature["dtype"], tuple(feature["shape"])
    if dtype in ("string",):
        return pa.string()
    base = pa.from_numpy_dtype(np.dtype(dtype)) if dtype != "bool" else pa.bool_()
    if shape == (1,):
        return base
    if len(shape) == 1:
        return pa.list_(base, shape[0])
    raise ValueError(
        f"feature with dtype {dtype!r} and shape {shape} is not supported (only scalars and 1-D)"
    )


def _hf_feature(feature: Mapping[str, Any]) -> dict[str, Any]:
    value = {"dtype": feature["dtype"], "_type": "Value"}
    if tuple(feature["shape"]) == (1,):
        return value
    return {"feature": value, "length": int(feature["shape"][0]), "_type": "List"}


def hf_schema_metadata(features: Mapping[str, Mapping[str, Any]]) -> dict[bytes, bytes]:
    """The ``huggingface`` schema metadata lerobot's data parquet files carry (for ``datasets``)."""
    hf = {k: _hf_feature(f) for k, f in features.items() if not is_video(f)}
    return {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}


def tasks_schema_metadata() -> dict[bytes, bytes]:
    """pandas metadata that makes ``pd.read_parquet(tasks.parquet)`` index rows by task, as lerobot does."""
    meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }  # fmt: skip
    return {b"pandas": json.dumps(meta).encode()}


def make_info(
    features: Mapping[str, Mapping[str, Any]],
    fps: int,
    robot_type: str | None,
    total_episodes: int,
    total_frames: int,
    total_tasks: int,
    data_files_size_mb: float = DATA_FILES_SIZE_MB,
    video_files_size_mb: float = VIDEO_FILES_SIZE_MB,
) -> dict[str, Any]:
    """``meta/info.json`` with lerobot 0.6's keys and key order."""
    return {
        "codebase_version": CODEBASE_VERSION,
        "fps": fps,
        "features": {**features, **DEFAULT_FEATURES},
        "total_episodes": total_episodes,
        "total_frames": total_frames,
        "total_tasks": total_tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": data_files_size_mb,
        "video_files_size_in_mb": video_files_size_mb,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if any(is_video(f) for f in features.values()) else None,
        "robot_type": robot_type,
        "splits": {"train": f"0:{total_episodes}"},
    }
