"""Read a LeRobotDataset v3.0 (local directory or Hugging Face hub repo) without the lerobot package.

Low-dimensional columns (actions, state, indices) are read from ``data/*.parquet`` into memory once
and checked (lengths, frame order, NaN/inf). Video frames are decoded on demand by
:class:`~tvfdit.data.video.VideoReader`, one open container per file (a small LRU), seeking to the
keyframe before the wanted timestamp. Open it, then use :meth:`LeRobotV3Dataset.frames`,
:meth:`~LeRobotV3Dataset.iter_frames` and :meth:`~LeRobotV3Dataset.episode_column`.
"""

from __future__ import annotations

import os
import re
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tvfdit.data import v3_format as fmt
from tvfdit.data.errors import (
    DatasetFormatError,
    LengthMismatchError,
    MissingFeatureError,
    NonFiniteValueError,
    VideoDecodeError,
)
from tvfdit.data.stats import stats_from_json
from tvfdit.data.video import VideoReader

_REPO_ID = re.compile(r"^[\w.-]+/[\w.-]+$")


@dataclass(frozen=True)
class VideoSpan:
    """Where one episode of one camera lies in a video file (seconds)."""

    path: Path
    from_timestamp: float
    to_timestamp: float


@dataclass(frozen=True)
class EpisodeMeta:
    """One row of ``meta/episodes``: ``length`` frames, rows ``from_index:to_index`` of the data."""

    index: int
    length: int
    tasks: tuple[str, ...]
    from_index: int
    to_index: int
    data_file: Path
    videos: dict[str, VideoSpan] = field(default_factory=dict)


def resolve_root(
    source: str | Path, revision: str | None = None, cache_dir: str | Path | None = None
) -> Path:
    """A local dataset directory, or a hub repo id fetched with ``snapshot_download(repo_type="dataset")``."""
    path = Path(source).expanduser()
    if path.exists():
        return path
    if _looks_local(str(source), path):
        raise DatasetFormatError(_no_such_folder(source, path))
    if not _REPO_ID.match(str(source)):
        raise DatasetFormatError(
            f"{source!r} is neither an existing directory nor a hub repo id 'owner/name'"
        )
    from huggingface_hub import snapshot_download

    try:
        return Path(
            snapshot_download(str(source), repo_type="dataset", revision=revision, cache_dir=cache_dir)
        )
    except Exception as e:  # network, auth, missing repo: all end the same way for the user
        raise DatasetFormatError(
            f"could not download dataset {source!r} from the Hugging Face hub ({type(e).__name__}: {e}). "
            "Check the repo id and your network/token, or download it yourself and pass the local directory."
        ) from e


def _looks_local(text: str, path: Path) -> bool:
    """Whether a missing ``source`` was meant as a local folder, not a hub repo id: it starts with ``.``,
    ``/``, ``~`` or ``data/``, or its parent folder exists."""
    return text.startswith((".", "/", "~", "data/")) or (
        str(path.parent) not in ("", ".") and path.parent.is_dir()
    )


def _no_such_folder(source: str | Path, path: Path) -> str:
    """``no such dataset folder``, with the nearest sibling folder as a did-you-mean (else the siblings)."""
    from tvfdit.config import did_you_mean

    parent = path.parent
    siblings = sorted(str(parent / p.name) for p in parent.iterdir() if p.is_dir()) if parent.is_dir() else []
    hint = did_you_mean(str(path), siblings)
    if siblings and not hint:
        where = "the current folder" if str(parent) == "." else str(parent)
        hint = f" {where} holds {', '.join(Path(s).name for s in siblings[:8])}."
    return (
        f"no such dataset folder {str(source)!r}.{hint} Give an existing LeRobotDataset v3 folder, or a hub "
        "repo id 'owner/name'"
    )


def _column_to_numpy(col: pa.ChunkedArray, feature: dict[str, Any], n: int) -> np.ndarray:
    """A parquet column -> (N,) or (N, D) numpy array."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)
    return arr.to_numpy(zero_copy_only=False)


class LeRobotV3Dataset:
    """A LeRobotDataset v3.0 opened for reading.

    ``source``: a local directory or a hub repo id. ``check_videos`` opens every video file once,
    checks that it covers its episodes and decodes the last frame an episode needs from it (fast;
    turns truncated files into errors at open time, also those whose header still promises every
    frame). Every file the metadata names must lie inside the root.
    """

    def __init__(
        self,
        source: str | Path,
        *,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        check_videos: bool = True,
        max_open_videos: int = 16,
    ) -> None:
        self.root = resolve_root(source, revision, cache_dir)
        self.info = self._read_info()
        self.fps: int = int(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.camera_keys: list[str] = [k for k, f in self.features.items() if fmt.is_video(f)]
        self.tasks: list[str] = self._read_tasks()
        self.episodes: dict[int, EpisodeMeta] = self._read_episodes()
        self.episode_indices: list[int] = sorted(self.episodes)
        self._pos = {ep: i for i, ep in enumerate(self.episode_indices)}
        self._columns, self._starts = self._read_data()
        self.stats = self._read_stats()
        self._max_open = max_open_videos
        self._readers: OrderedDict[Path, VideoReader] = OrderedDict()
        self._pid = os.getpid()
        if check_videos:
            self._check_videos()

    # ---------------------------------------------------------------------------------- metadata
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return sum(e.length for e in self.episodes.values())

    def episode(self, ep: int) -> EpisodeMeta:
        if ep not in self.episodes:
            raise IndexError(f"episode {ep} is not in {self.root} (episodes {self.episode_indices[:5]}...)")
        return self.episodes[ep]

    def files(self) -> list[Path]:
        """The episodes metadata, data and video files the dataset's frames come from, sorted."""
        out = set((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        for e in self.episodes.values():
            out.add(e.data_file)
            out.update(span.path for span in e.videos.values())
        return sorted(out)

    def require(self, key: str) -> dict[str, Any]:
        """The ``info.json`` feature ``key``; :class:`MissingFeatureError` naming what exists otherwise."""
        if key not in self.features:
            raise MissingFeatureError(
                f"feature {key!r} is not in {self.root / fmt.INFO_PATH}; it has {sorted(self.features)}. "
                "Fix the key mapping (camera/action/state keys) or the dataset."
            )
        return self.features[key]

    def episode_column(self, key: str, ep: int) -> np.ndarray:
        """Column ``key`` of episode ``ep``: (L,) or (L, D) numpy array (a view; do not modify)."""
        self.require(key)
        if key not in self._columns:
            dtype = self.features[key]["dtype"]
            hint = "read it with frames()/iter_frames()" if dtype == "video" else "it is not supported"
            raise MissingFeatureError(f"{key!r} is a {dtype} feature of {self.root}, not a column: {hint}")
        if ep not in self._pos:
            self.episode(ep)  # raises naming the episode
        i = self._pos[ep]
        return self._columns[key][self._starts[i] : self._starts[i + 1]]

    def frame_task(self, ep: int, frame: int) -> str:
        """Task string of frame ``frame`` of episode ``ep`` (from its ``task_index``)."""
        return self.tasks[int(self.episode_column("task_index", ep)[frame])]

    # ---------------------------------------------------------------------------------- video
    def frames(self, key: str, ep: int, frame_indices: Sequence[int]) -> np.ndarray:
        """Frames of camera ``key``, episode ``ep`` -> ``(N, H, W, 3)`` uint8 RGB at native size."""
        span, idx = self._span(key, ep, frame_indices)
        try:
            return self._reader(span.path).read([span.from_timestamp + i / self.fps for i in idx])
        except VideoDecodeError as e:
            raise VideoDecodeError(f"{e} [camera {key!r}, episode {ep}, frames {list(idx)}]") from e

    def iter_frames(self, key: str, ep: int, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Decode frames ``start:stop`` of camera ``key``, episode ``ep`` in order; each (H, W, 3) uint8."""
        stop = self.episode(ep).length if stop is None else stop
        span, idx = self._span(key, ep, range(start, stop))
        reader = self._reader(span.path)
        it = reader.iter_timestamps(span.from_timestamp + i / self.fps for i in idx)
        for i in idx:
            try:
                yield next(it)
            except VideoDecodeError as e:
                raise VideoDecodeError(f"{e} [camera {key!r}, episode {ep}, frame {i}]") from e

    def close(self) -> None:
        for r in self._readers.values():
            r.close()
        self._readers.clear()

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers open their own containers
        state = self.__dict__.copy()
        state["_readers"] = OrderedDict()
        return state

    def _span(self, key: str, ep: int, frame_indices: Sequence[int]) -> tuple[VideoSpan, list[int]]:
        if not fmt.is_video(self.require(key)):
            raise MissingFeatureError(
                f"{key!r} is not a video feature of {self.root}; cameras: {self.camera_keys}"
            )
        e = self.episode(ep)
        idx = [int(i) for i in frame_indices]
        bad = [i for i in idx if not 0 <= i < e.length]
        if bad:
            raise IndexError(f"frames {bad} are outside episode {ep} of {self.root} (length {e.length})")
        return e.videos[key], idx

    def _reader(self, path: Path) -> VideoReader:
        if os.getpid() != self._pid:  # forked worker: never share the parent's file offsets
            self._readers, self._pid = OrderedDict(), os.getpid()
        if path in self._readers:
            self._readers.move_to_end(path)
            return self._readers[path]
        if len(self._readers) >= self._max_open:
            self._readers.popitem(last=False)[1].close()
        self._readers[path] = VideoReader(path, self.fps)
        return self._readers[path]

    def _check_videos(self) -> None:
        last: dict[Path, tuple[VideoSpan, int]] = {}  # file -> span and index of its last episode
        for e in self.episodes.values():
            for span in e.videos.values():
                if span.path not in last or span.to_timestamp > last[span.path][0].to_timestamp:
                    last[span.path] = (span, e.index)
        for path, (span, ep) in last.items():
            if not path.exists():
                raise DatasetFormatError(
                    f"video file {path} (episode {ep}) is missing; re-download the dataset"
                )
            try:
                with VideoReader(path, self.fps) as r:
                    self._check_video_end(r, span, ep)
            except VideoDecodeError as e:
                raise VideoDecodeError(f"{e} [holds episodes up to {ep}]") from e

    def _check_video_end(self, reader: VideoReader, span: VideoSpan, ep: int) -> None:
        """The file's header covers ``span`` (of episode ``ep``, the file's last) and the span's last
        frame decodes: a frame count in a header written before the frames (moov first) survives a
        truncated file."""
        duration, path, end = reader.duration, reader.path, span.to_timestamp
        if duration + 0.5 / self.fps < end:
            n_have, n_want = round(duration * self.fps), round(end * self.fps)
            raise LengthMismatchError(
                f"video {path} has {n_have} frames ({duration:.3f}s) but episode {ep} ends at {end:.3f}s "
                f"(frame {n_want - 1}); the file is truncated or the episodes metadata is wrong. "
                "Re-encode or re-download it."
            )
        frame = self.episodes[ep].length - 1
        t = span.from_timestamp + frame / self.fps
        try:
            reader.read([t])
        except VideoDecodeError as e:
            raise VideoDecodeError(
                f"video {path}: frame {frame} of episode {ep} (t={t:.3f}s), the last one the file must "
                f"hold, does not decode although its header lists {round(duration * self.fps)} frames; "
                "the file is truncated or damaged. Re-download or re-encode it."
            ) from e

    # ---------------------------------------------------------------------------------- loading
    def _read_info(self) -> dict[str, Any]:
        path = self.root / fmt.INFO_PATH
        if not path.exists():
            raise DatasetFormatError(f"{path} is missing: {self.root} is not a LeRobotDataset")
        info = fmt.read_json(path)
        if not isinstance(info, dict):
            raise DatasetFormatError(
                f"{path} holds a JSON {type(info).__name__}, not an object; re-download or re-convert the dataset"
            )
        version = info.get("codebase_version")
        if version != fmt.CODEBASE_VERSION:
            raise DatasetFormatError(
                f"{path}: codebase_version {version!r}, only 'v3.0' is supported; "
                "convert older datasets with lerobot's v2.1 -> v3.0 conversion script"
            )
        for key in ("fps", "features", "data_path"):
            if key not in info:
                raise DatasetFormatError(f"{path} lacks the key {key!r}")
        if any(fmt.is_video(f) for f in info["features"].values()) and not info.get("video_path"):
            raise DatasetFormatError(
                f"{path} declares video features but no video_path; lerobot writes {fmt.VIDEO_PATH!r}"
            )
        return info

    def _read_tasks(self) -> list[str]:
        path = self.root / fmt.TASKS_PATH
        if not path.exists():
            raise DatasetFormatError(f"{path} is missing; every v3 dataset lists its tasks there")
        t = fmt.read_parquet(path)
        name = "task" if "task" in t.column_names else "__index_level_0__"
        if name not in t.column_names or "task_index" not in t.column_names:
            raise DatasetFormatError(f"{path} needs columns 'task_index' and 'task', has {t.column_names}")
        pairs = sorted(zip(t.column("task_index").to_pylist(), t.column(name).to_pylist()))
        if [i for i, _ in pairs] != list(range(len(pairs))):
            raise DatasetFormatError(
                f"{path}: task_index must be 0..{len(pairs) - 1}, got {[i for i, _ in pairs]}"
            )
        return [task for _, task in pairs]

    def _read_episodes(self) -> dict[int, EpisodeMeta]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetFormatError(f"no episodes metadata under {self.root / 'meta' / 'episodes'}")
        base = ["episode_index", "length", "tasks", "dataset_from_index", "dataset_to_index"]
        base += ["data/chunk_index", "data/file_index"]
        vid = [f"videos/{k}/{c}" for k in self.camera_keys for c in ("chunk_index", "file_index")]
        vid += [f"videos/{k}/{c}" for k in self.camera_keys for c in ("from_timestamp", "to_timestamp")]
        episodes: dict[int, EpisodeMeta] = {}
        for path in files:
            names = fmt.read_parquet_schema(path).names
            missing = [c for c in base + vid if c not in names]
            if missing:
                raise MissingFeatureError(
                    f"episodes metadata {path} lacks columns {missing}; rewrite the metadata"
                )
            for r in fmt.read_parquet(path, columns=base + vid).to_pylist():
                episodes[int(r["episode_index"])] = self._episode(r)
        return episodes

    def _episode(self, r: dict[str, Any]) -> EpisodeMeta:
        """One row of ``meta/episodes``; its files' paths from the templates, kept inside the root."""
        data_file = fmt.path_in_root(
            self.root,
            self.info["data_path"],
            chunk_index=r["data/chunk_index"],
            file_index=r["data/file_index"],
        )
        videos = {
            k: VideoSpan(
                fmt.path_in_root(
                    self.root, self.info["video_path"], video_key=k,
                    chunk_index=r[f"videos/{k}/chunk_index"], file_index=r[f"videos/{k}/file_index"],
                ),
                float(r[f"videos/{k}/from_timestamp"]),
                float(r[f"videos/{k}/to_timestamp"]),
            )
            for k in self.camera_keys
        }  # fmt: skip
        return EpisodeMeta(
            int(r["episode_index"]), int(r["length"]), tuple(r["tasks"] or ()), int(r["dataset_from_index"]),
            int(r["dataset_to_index"]), data_file, videos,
        )  # fmt: skip

    def _read_data(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        keys = [k for k, f in self.features.items() if fmt.is_numeric(f)]  # image/string columns: not read
        files = sorted({e.data_file for e in self.episodes.values()})
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        file_of_row: list[np.ndarray] = []
        for fi, path in enumerate(files):
            if not path.exists():
                raise DatasetFormatError(f"data file {path} is missing; re-download the dataset")
            table = fmt.read_parquet(path)
            missing = [k for k in keys if k not in table.column_names]
            if missing:
                raise MissingFeatureError(
                    f"data file {path} lacks columns {missing} that {fmt.INFO_PATH} declares; "
                    "the dataset is incomplete (re-download or re-convert it)"
                )
            for k in keys:
                parts[k].append(_column_to_numpy(table.column(k), self.features[k], table.num_rows))
            file_of_row.append(np.full(table.num_rows, fi))
        cols = {k: np.concatenate(v) for k, v in parts.items()}
        row_file = np.concatenate(file_of_row)
        order = np.lexsort((cols["frame_index"], cols["episode_index"]))
        cols = {k: v[order] for k, v in cols.items()}
        row_file = row_file[order]
        starts = np.searchsorted(cols["episode_index"], [*self.episode_indices, np.iinfo(np.int64).max])
        for i, ep in enumerate(self.episode_indices):
            e, (a, b) = self.episodes[ep], (starts[i], starts[i + 1])
            if b - a != e.length:
                raise LengthMismatchError(
                    f"episode {ep}: meta/episodes says {e.length} frames but {e.data_file} has {b - a} rows; "
                    "the data file or the episodes metadata is corrupt (re-download or re-convert)"
                )
            wrong = np.nonzero(cols["frame_index"][a:b] != np.arange(e.length))[0]
            if len(wrong):
                raise LengthMismatchError(
                    f"episode {ep} in {e.data_file}: frame_index is not 0..{e.length - 1} "
                    f"(first gap at frame {int(wrong[0])}); frames are missing or duplicated"
                )
        if "task_index" in cols:
            self._check_task_index(cols, files, row_file)
        for k in keys:
            v = cols[k]
            if np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all():
                row = int(np.nonzero(~np.isfinite(v.reshape(len(v), -1)).all(1))[0][0])
                ep, frame = int(cols["episode_index"][row]), int(cols["frame_index"][row])
                raise NonFiniteValueError(
                    f"{k!r} has NaN/inf at episode {ep}, frame {frame} in {files[row_file[row]]}; "
                    "fix or drop that episode before training"
                )
        return cols, starts

    def _check_task_index(self, cols: dict[str, np.ndarray], files: list[Path], row_file: np.ndarray) -> None:
        """Every frame's ``task_index`` names a row of ``meta/tasks.parquet`` (a -1 would read the last)."""
        v = cols["task_index"].reshape(len(cols["task_index"]), -1)[:, 0]
        bad = np.nonzero((v < 0) | (v >= len(self.tasks)))[0]
        if len(bad):
            row = int(bad[0])
            ep, frame = int(cols["episode_index"][row]), int(cols["frame_index"][row])
            raise DatasetFormatError(
                f"{self.root}: episode {ep}, frame {frame} has task_index {int(v[row])} in "
                f"{files[row_file[row]]}, but {fmt.TASKS_PATH} lists {len(self.tasks)} tasks "
                f"(0..{len(self.tasks) - 1}); re-convert the dataset or fix that episode's task_index"
            )

    def _read_stats(self) -> dict[str, dict[str, np.ndarray]]:
        path = self.root / fmt.STATS_PATH
        return stats_from_json(fmt.read_json(path)) if path.exists() else {}
