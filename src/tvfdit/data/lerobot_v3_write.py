"""Write a LeRobotDataset v3.0 (the layout lerobot 0.6 writes) without the lerobot package.

::

    w = LeRobotV3Writer(out, fps=50, features={"observation.images.cam_high": video_feature(480, 640),
                                                "action": vector_feature(14)})
    w.add_episode({"observation.images.cam_high": frames, "action": actions}, task="transfer the cube.")
    w.finalize()

Episodes go back to back into ``data/chunk-XXX/file-XXX.parquet`` (one row group per episode) and
``videos/<camera>/chunk-XXX/file-XXX.mp4``; a new file starts once one passes its size limit.
Statistics (per episode in ``meta/episodes``, over the dataset in ``meta/stats.json``) are exact.

The dataset is built in a hidden folder beside ``out`` (``.OUT.partial-PID-XXXXXXXX``) and renamed to
``out`` by ``finalize``, so ``out`` never holds a half-written dataset and an old dataset there is
removed only once the new one is whole; the partial folders of killed writers are removed as the
next writer of ``out`` starts (:func:`tvfdit.fsio.sweep_leftovers`). An existing ``out`` is replaced only with ``overwrite=True`` and only if it is a dataset as
this writer leaves one; an ``out`` that is, holds or lies inside one of the ``inputs`` is refused
(:func:`check_output`). An ``out`` that is an empty folder, or a mount point (which cannot be
renamed), is written in place instead; a failed write empties it again.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tvfdit.data import v3_format as fmt
from tvfdit.data.errors import (
    LengthMismatchError,
    MissingFeatureError,
    NonFiniteValueError,
    UnsafeOutputError,
)
from tvfdit.data.stats import FeatureStats, ImageStats, stats_to_json
from tvfdit.data.video import VideoEncoding, VideoWriter
from tvfdit.fsio import partial_path, replace_dir, sweep_leftovers

_FRAME_BATCH = 64  # frames read at a time from an array-like (e.g. an h5py dataset)
_DATASET_ENTRIES = frozenset({"meta", "data", "videos"})  # the top level of a dataset the writer leaves


def check_output(root: str | Path, *, overwrite: bool, inputs: Iterable[str | Path] = ()) -> Path:
    """``root`` resolved, if a writer may write a dataset there; :class:`UnsafeOutputError` otherwise.

    Refused: a ``root`` that is, contains or lies inside one of ``inputs`` (the files or folders the
    dataset is made from), and an existing non-empty ``root`` unless ``overwrite`` is set and it is a
    LeRobotDataset v3 as this writer leaves one (``meta/info.json`` of v3.0; only ``meta/``,
    ``data/`` and ``videos/`` at its top).
    """
    target = Path(root).expanduser().resolve()
    for p in inputs:
        src = Path(p).expanduser().resolve()
        if src == target or target in src.parents or src in target.parents:
            where = "is" if src == target else "contains" if target in src.parents else "lies inside"
            raise UnsafeOutputError(
                f"the output {target} {where} the input {src}: writing the dataset there would delete or "
                "mix with its own input. Choose an output directory (--out) outside the inputs."
            )
    if not target.exists() or (target.is_dir() and not any(target.iterdir())):
        return target
    if not overwrite:
        raise UnsafeOutputError(
            f"{target} exists and is not empty; pass overwrite (--overwrite) to replace the dataset "
            "there, or choose another output path"
        )
    why = _not_a_dataset(target)
    if why is not None:
        raise UnsafeOutputError(
            f"refusing to replace {target}: {why}, so it is not a dataset this writer wrote. "
            "Delete it yourself if it is meant to go, or choose another output path."
        )
    return target


def _not_a_dataset(root: Path) -> str | None:
    """Why ``root`` is not a LeRobotDataset v3 as the writer leaves one; None when it is one."""
    if not root.is_dir():
        return "it is not a directory"
    extra = sorted(p.name for p in root.iterdir() if p.name not in _DATASET_ENTRIES)
    if extra:
        return f"it holds {extra[:5]} besides meta/, data/ and videos/"
    info = root / fmt.INFO_PATH
    try:
        version = json.loads(info.read_text()).get("codebase_version")
    except (OSError, ValueError, AttributeError) as e:
        return f"{info} is missing or unreadable ({type(e).__name__})"
    if version != fmt.CODEBASE_VERSION:
        return f"{info} has codebase_version {version!r}, not {fmt.CODEBASE_VERSION!r}"
    return None


def _empty(folder: Path) -> None:
    """Delete what ``folder`` holds (it was empty, a dataset :func:`check_output` accepted, or what
    this writer put there), keeping the folder itself."""
    for p in folder.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def video_feature(height: int, width: int) -> dict[str, Any]:
    """A camera feature: RGB frames ``(height, width, 3)`` stored as video."""
    return {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"]}


def vector_feature(dim: int, names: Sequence[str] | None = None, dtype: str = "float32") -> dict[str, Any]:
    """A 1-D numeric feature of ``dim`` values per frame (action, state)."""
    names = list(names) if names is not None else None
    if names is not None and len(names) != dim:
        raise ValueError(f"vector_feature: {len(names)} names for dim {dim}")
    return {"dtype": dtype, "shape": [dim], "names": names}


class LeRobotV3Writer:
    """Builds a v3.0 dataset in ``root`` episode by episode; call :meth:`finalize` at the end.

    ``overwrite``: replace a dataset already at ``root``. ``inputs``: the files or folders the episodes
    are read from; ``root`` must neither be, hold nor lie inside any of them (see :func:`check_output`).
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        *,
        robot_type: str | None = None,
        encoding: VideoEncoding | None = None,
        overwrite: bool = False,
        inputs: Iterable[str | Path] = (),
        data_files_size_mb: float = fmt.DATA_FILES_SIZE_MB,
        video_files_size_mb: float = fmt.VIDEO_FILES_SIZE_MB,
    ) -> None:
        self.root = Path(root)
        self._overwrite, self._inputs = overwrite, tuple(inputs)
        self._target = check_output(self.root, overwrite=overwrite, inputs=self._inputs)
        self.fps, self.robot_type = int(fps), robot_type
        self.encoding = encoding or VideoEncoding()
        clash = [k for k in features if k in fmt.DEFAULT_FEATURES]
        if clash:
            raise ValueError(f"features {clash} are written by the writer itself; leave them out")
        self.features: dict[str, dict[str, Any]] = {k: dict(f) for k, f in features.items()}
        for _k, f in self.features.items():
            if fmt.is_video(f):
                h, w, _ = f["shape"]
                f["info"] = self.encoding.info(h, w, self.fps)
            else:
                fmt.arrow_type(f)  # rejects unsupported shapes now, not after an hour of encoding
        self._cams = [k for k, f in self.features.items() if fmt.is_video(f)]
        self._sizes_mb = (data_files_size_mb, video_files_size_mb)
        self._data_limit = data_files_size_mb * 1024**2
        self._video_limit = video_files_size_mb * 1024**2
        self._schema = pa.schema(
            [
                (k, fmt.arrow_type(f))
                for k, f in {**self.features, **fmt.DEFAULT_FEATURES}.items()
                if not fmt.is_video(f)
            ],
            metadata=fmt.hf_schema_metadata({**self.features, **fmt.DEFAULT_FEATURES}),
        )
        self._tasks: dict[str, int] = {}
        self._episodes: list[dict[str, Any]] = []
        self._stats: dict[str, FeatureStats | ImageStats] = {}
        self._n_frames = 0
        self._data: tuple[pq.ParquetWriter, int, float] | None = None  # writer, file number, bytes
        self._n_data_files = 0
        self._videos: dict[str, tuple[VideoWriter, int]] = {}
        self._n_video_files = dict.fromkeys(self._cams, 0)
        t = self._target
        self._in_place = t.is_dir() and (not any(t.iterdir()) or os.path.ismount(t))
        if self._in_place:  # empty (nothing to lose) or a mount point: the old dataset goes now
            _empty(t)
            self._dir = t
        else:  # built here and renamed to the root by finalize (mkdir, not mkdtemp: umask modes)
            sweep_leftovers(t.parent, t.name)  # the partial folders of killed writers of this root
            self._dir = partial_path(t)
            self._dir.mkdir(parents=True)

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return self._n_frames

    # ---------------------------------------------------------------------------------- episodes
    def add_episode(self, data: Mapping[str, Any], task: str | Sequence[str]) -> int:
        """Append one episode; returns its index.

        ``data[key]``: ``(L, H, W, 3)`` uint8 for cameras (any array-like that slices, e.g. h5py),
        ``(L, D)`` for vector features. ``task``: one string, or one per frame.
        """
        ep = len(self._episodes)
        missing = [k for k in self.features if k not in data]
        if missing:
            raise MissingFeatureError(f"episode {ep} lacks features {missing}; it has {sorted(data)}")
        extra = [k for k in data if k not in self.features]
        if extra:
            raise MissingFeatureError(f"episode {ep} has {extra}, which are not declared in features")
        length = len(next(iter(data.values())))
        for k in self.features:
            if len(data[k]) != length:
                raise LengthMismatchError(f"episode {ep}: {k!r} has {len(data[k])} frames, expected {length}")
        if length == 0:
            raise ValueError(f"episode {ep} is empty")
        tasks = [task] * length if isinstance(task, str) else list(task)
        if len(tasks) != length:
            raise LengthMismatchError(f"episode {ep}: {len(tasks)} tasks for {length} frames")
        task_index = np.array([self._tasks.setdefault(t, len(self._tasks)) for t in tasks], dtype=np.int64)

        for k in self._cams:
            first, (h, w, _) = np.asarray(data[k][:1]), self.features[k]["shape"]
            if first.dtype != np.uint8 or first.shape[1:] != (h, w, 3):
                raise ValueError(
                    f"episode {ep}, camera {k!r}: expected uint8 frames (L, {h}, {w}, 3), "
                    f"got {first.dtype} (L, {', '.join(map(str, first.shape[1:]))})"
                )

        row: dict[str, Any] = {"episode_index": ep, "tasks": list(dict.fromkeys(tasks)), "length": length}
        columns = self._columns(data, ep, length, task_index)
        row.update(self._write_data(columns, length))
        ep_stats = {k: self._video(k, data[k], row, ep) for k in self._cams}
        for k, v in columns.items():
            ep_stats[k] = FeatureStats()
            ep_stats[k].update(v)
        for k, s in ep_stats.items():
            self._stats.setdefault(k, type(s)()).merge(s)  # type: ignore[arg-type]
            for name, value in s.result().items():
                row[f"stats/{k}/{name}"] = np.asarray(value).tolist()
        self._episodes.append(row)
        self._n_frames += length
        return ep

    def _columns(self, data: Mapping[str, Any], ep: int, length: int, task_index: np.ndarray) -> dict:
        cols: dict[str, np.ndarray] = {}
        for k, f in self.features.items():
            if fmt.is_video(f):
                continue
            v = np.asarray(data[k], dtype=f["dtype"]).reshape(length, *f["shape"])
            if f["shape"] == [1] or tuple(f["shape"]) == (1,):
                v = v.reshape(length)
            if np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all():
                frame = int(np.nonzero(~np.isfinite(v.reshape(length, -1)).all(1))[0][0])
                raise NonFiniteValueError(
                    f"episode {ep}: {k!r} has NaN/inf at frame {frame}; fix the source data"
                )
            cols[k] = v
        frame_index = np.arange(length, dtype=np.int64)
        cols["timestamp"] = (frame_index / self.fps).astype(np.float32)
        cols["frame_index"] = frame_index
        cols["episode_index"] = np.full(length, ep, dtype=np.int64)
        cols["index"] = self._n_frames + frame_index
        cols["task_index"] = task_index
        return cols

    def _write_data(self, columns: dict[str, np.ndarray], length: int) -> dict[str, int]:
        arrays = []
        for field in self._schema:
            v = columns[field.name]
            if v.ndim == 2:
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]))
            else:
                arrays.append(pa.array(v, type=field.type))
        table = pa.Table.from_arrays(arrays, schema=self._schema)
        if self._data is not None and self._data[2] >= self._data_limit:
            self._data[0].close()
            self._data = None
        if self._data is None:
            chunk, file = fmt.chunk_file(self._n_data_files)
            path = self._dir / fmt.DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data = (pq.ParquetWriter(path, self._schema), self._n_data_files, 0.0)
            self._n_data_files += 1
        writer, n, size = self._data
        writer.write_table(table, row_group_size=length)
        self._data = (writer, n, size + table.nbytes)
        chunk, file = fmt.chunk_file(n)
        return {
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": self._n_frames,
            "dataset_to_index": self._n_frames + length,
        }

    def _video(self, key: str, frames: Any, row: dict[str, Any], ep: int) -> ImageStats:
        h, w, _ = self.features[key]["shape"]
        if key in self._videos and self._videos[key][0].bytes_written >= self._video_limit:
            self._videos.pop(key)[0].close()
        if key not in self._videos:
            chunk, file = fmt.chunk_file(self._n_video_files[key])
            path = self._dir / fmt.VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            self._videos[key] = (VideoWriter(path, self.fps, h, w, self.encoding), self._n_video_files[key])
            self._n_video_files[key] += 1
        writer, n = self._videos[key]
        start = writer.n_frames
        stats = ImageStats()
        for i in range(0, len(frames), _FRAME_BATCH):
            batch = np.asarray(frames[i : i + _FRAME_BATCH])
            if batch.dtype != np.uint8 or batch.shape[1:] != (h, w, 3):
                raise ValueError(
                    f"episode {ep}, camera {key!r}, frames {i}..: expected uint8 (N, {h}, {w}, 3), "
                    f"got {batch.dtype} {batch.shape}"
                )
            writer.write(batch)
            stats.update(batch)
        chunk, file = fmt.chunk_file(n)
        row[f"videos/{key}/chunk_index"] = chunk
        row[f"videos/{key}/file_index"] = file
        row[f"videos/{key}/from_timestamp"] = start / self.fps
        row[f"videos/{key}/to_timestamp"] = writer.n_frames / self.fps
        return stats

    # ---------------------------------------------------------------------------------- finish
    def finalize(self) -> Path:
        """Close the files, write ``meta/`` (info, stats, tasks, episodes) and move the dataset to the
        root (replacing the dataset there, if ``overwrite``). Returns the root."""
        if not self._episodes:
            raise ValueError(f"no episodes were added to {self.root}")
        self._close_files()
        meta = self._dir / "meta"
        episodes_path = self._dir / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        rows = [{**r, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0} for r in self._episodes]
        pq.write_table(pa.Table.from_pylist(rows), episodes_path)
        tasks = pa.table(
            {"task_index": pa.array(list(self._tasks.values()), pa.int64()), "task": list(self._tasks)}
        ).replace_schema_metadata(fmt.tasks_schema_metadata())
        pq.write_table(tasks, self._dir / fmt.TASKS_PATH)
        stats = {k: s.result() for k, s in self._stats.items()}
        (meta / "stats.json").write_text(json.dumps(stats_to_json(stats), indent=4))
        info = fmt.make_info(
            self.features, self.fps, self.robot_type, len(self._episodes), self._n_frames, len(self._tasks),
            *self._sizes_mb,
        )  # fmt: skip
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        if self._in_place:
            return self.root
        try:  # the root may have changed while the episodes were written
            check_output(self._target, overwrite=self._overwrite, inputs=self._inputs)
        except UnsafeOutputError as e:  # under a name no later writer sweeps away
            kept = self._target.with_name(f"{self._target.name}.finished-{uuid.uuid4().hex[:8]}")
            os.replace(self._dir, kept)
            self._dir = kept
            raise UnsafeOutputError(f"{e} The finished dataset is kept in {kept}.") from e
        replace_dir(self._dir, self._target)  # an interruption leaves the old dataset or the new one
        return self.root

    def _close_files(self) -> None:
        if self._data is not None:
            self._data[0].close()
            self._data = None
        for writer, _ in self._videos.values():
            writer.close()
        self._videos.clear()

    def _discard(self) -> None:
        """Close the files and delete the unfinished dataset (the root is left as it was, or empty)."""
        try:
            self._close_files()
        finally:
            if self._in_place:
                _empty(self._dir)
            else:
                shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> LeRobotV3Writer:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None:
            self._discard()
            return
        try:
            self.finalize()
        except UnsafeOutputError:  # the root changed meanwhile: the finished dataset stays for the user
            raise
        except BaseException:
            if self._dir.exists():
                self._discard()
            raise
