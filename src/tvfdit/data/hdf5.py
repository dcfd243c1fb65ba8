"""Import ALOHA/ACT HDF5 episodes into a LeRobotDataset v3.

One file per episode::

    /observations/images/<cam>  (T, H, W, 3) uint8   (or JPEG bytes, ACT's ``compress`` attribute)
    /observations/qpos          (T, 14)  -> observation.state
    /observations/qvel, /observations/effort (T, 14), optional -> observation.velocity / .effort
    /action                     (T, 14)  -> action
    attrs["sim"]                optional, ignored

Cameras become ``observation.images.<cam>``. Frames are streamed from the file to the encoder in
batches, so an episode never has to fit in memory.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import av
import h5py
import numpy as np
from tqdm.auto import tqdm

from tvfdit.data import v3_format as fmt
from tvfdit.data.errors import DatasetError, DatasetFormatError, LengthMismatchError, MissingInputError
from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, check_output, vector_feature, video_feature
from tvfdit.data.units import check_units, gripper_columns, map_gripper
from tvfdit.data.video import VideoEncoding

_OPTIONAL = {"/observations/qvel": "observation.velocity", "/observations/effort": "observation.effort"}


def find_hdf5_files(paths: Sequence[str | Path] | str | Path) -> list[Path]:
    """Episode files from files and directories (``*.hdf5``/``*.h5``), in natural order (ep_2 < ep_10)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = [f for f in p.iterdir() if f.suffix in (".hdf5", ".h5")]
            if not found:
                raise MissingInputError(f"no .hdf5/.h5 files in {p}; give the folder of the episode files")
            files += sorted(found, key=_natural_key)
        elif p.is_file():
            files.append(p)
        else:
            raise MissingInputError(
                f"--hdf5 {p}: no such file or folder; give ALOHA/ACT .hdf5 episode files or folders of them"
            )
    return files


def _natural_key(p: Path) -> list[Any]:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


class _JpegFrames:
    """ACT's compressed images (padded JPEG bytes per frame) as an array-like of (H, W, 3) uint8."""

    def __init__(self, data: h5py.Dataset) -> None:
        self.data = data
        self._codec = av.CodecContext.create("mjpeg", "r")

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, sl: slice) -> np.ndarray:
        out = []
        for buf in self.data[sl]:
            frames = self._codec.decode(av.Packet(np.asarray(buf, dtype=np.uint8).tobytes()))
            out.append(frames[0].to_ndarray(format="rgb24"))
        return np.stack(out)


def _images(f: h5py.File, cam: str) -> Any:
    d = f[f"/observations/images/{cam}"]
    if d.ndim == 4 and d.dtype == np.uint8 and d.shape[-1] == 3:
        return d
    if d.ndim == 2 and d.dtype == np.uint8:  # compressed: (T, max_bytes)
        return _JpegFrames(d)
    raise DatasetFormatError(
        f"{f.filename}: /observations/images/{cam} is {d.dtype} {d.shape}; expected (T, H, W, 3) uint8 "
        "or ACT's JPEG-compressed (T, N) uint8"
    )


def _image_shape(images: Any) -> tuple[int, int]:
    return tuple(np.asarray(images[0:1]).shape[1:3])  # type: ignore[return-value]


def _features(f: h5py.File) -> tuple[dict[str, dict[str, Any]], list[str]]:
    for key in ("/observations/qpos", "/action", "/observations/images"):
        if key not in f:
            raise DatasetFormatError(f"{f.filename} lacks {key}; is this an ALOHA/ACT episode file?")
    cams = sorted(f["/observations/images"])
    if not cams:
        raise DatasetFormatError(f"{f.filename}: /observations/images holds no cameras")
    feats = {f"observation.images.{c}": video_feature(*_image_shape(_images(f, c))) for c in cams}
    for h5key, name in [
        ("/observations/qpos", "observation.state"),
        *_OPTIONAL.items(),
        ("/action", "action"),
    ]:
        if h5key in f:
            dim = f[h5key].shape[1]
            feats[name] = vector_feature(
                dim, list(fmt.ALOHA_MOTORS) if dim == len(fmt.ALOHA_MOTORS) else None
            )
    return feats, cams


def convert_hdf5(
    paths: Sequence[str | Path] | str | Path,
    out: str | Path,
    *,
    fps: int = 50,
    task: str = "",
    robot_type: str = "aloha",
    encoding: VideoEncoding | None = None,
    overwrite: bool = False,
    progress: bool = True,
    description: Any = None,
    gripper_range: tuple[float, float] | None = None,
) -> Path:
    """Convert ALOHA/ACT HDF5 episode files (or directories of them) into a v3 dataset at ``out``.

    Every episode gets the task ``task``. All files must have the same cameras, image sizes and keys.
    ``overwrite`` replaces a dataset at ``out``; an ``out`` that holds or lies inside the inputs, or
    that is not a dataset, is refused (:class:`~tvfdit.data.errors.UnsafeOutputError`). Returns ``out``.

    ``description``: the recording robot's :class:`~tvfdit.runtime.robot.RobotDescription`; every file's
    joints and grippers are checked against its limits before anything is written
    (:func:`~tvfdit.data.units.check_units`). ``gripper_range``: the raw ``(closed, open)`` gripper
    values, mapped to 0..1 in ``observation.state`` and ``action``.
    """
    files = find_hdf5_files(paths)
    if not task:
        raise ValueError("convert_hdf5 needs a task (the instruction the policy is prompted with)")
    inputs = [*([paths] if isinstance(paths, (str, Path)) else paths), *files]
    check_output(out, overwrite=overwrite, inputs=inputs)  # before any file is opened
    with h5py.File(files[0], "r") as f:
        features, cams = _features(f)
    vectors = _unit_mapper(files, features, description, gripper_range)
    writer = LeRobotV3Writer(
        out, fps, features, robot_type=robot_type, encoding=encoding, overwrite=overwrite, inputs=inputs
    )
    with writer:
        bar = tqdm(files, desc="convert", unit="episode", disable=not progress)
        for path in bar:
            with h5py.File(path, "r") as f:
                feats, _ = _features(f)
                if feats != features:
                    raise DatasetFormatError(
                        f"{path} has features {_describe(feats)} but {files[0]} has {_describe(features)}; "
                        "convert files of different layouts into separate datasets"
                    )
                data: dict[str, Any] = {f"observation.images.{c}": _images(f, c) for c in cams}
                data["observation.state"] = vectors(f["/observations/qpos"][()])
                data["action"] = vectors(f["/action"][()])
                data.update({name: f[k][()] for k, name in _OPTIONAL.items() if k in f})
                lengths = {k: len(v) for k, v in data.items()}
                if len(set(lengths.values())) != 1:
                    raise LengthMismatchError(
                        f"{path}: datasets have different lengths {lengths}; the file is corrupt"
                    )
                try:
                    writer.add_episode(data, task=task)
                except DatasetError as e:
                    raise type(e)(f"{path}: {e}") from e
            bar.set_postfix(frames=writer.num_frames)
    return Path(out)


def _unit_mapper(files: list[Path], features: dict[str, Any], description: Any, gripper_range: Any) -> Any:
    """The map of ``qpos`` / ``action`` arrays into policy units (``gripper_range``: the grippers to
    0..1), once every file's values pass :func:`~tvfdit.data.units.check_units` against ``description``."""
    names = list(description.joint_names) if description is not None else features["action"].get("names")
    columns = gripper_columns(names or [])
    if gripper_range is not None and not columns:
        raise DatasetFormatError(
            f"--gripper-range: {files[0]} names no gripper columns; give the --robot-type of the robot"
        )

    def vectors(values: np.ndarray) -> np.ndarray:
        return map_gripper(values, columns, gripper_range) if gripper_range is not None else values

    if description is not None:
        for path in files:
            with h5py.File(path, "r") as f:
                raw = {"observation.state": f["/observations/qpos"][()], "action": f["/action"][()]}
            if any(np.asarray(v).ndim != 2 or np.asarray(v).shape[1] != len(names) for v in raw.values()):
                continue  # another layout: the writer names it
            mapped = {k: vectors(v) for k, v in raw.items()}
            check_units(mapped, description, str(path), gripper_mapped=gripper_range is not None)
    return vectors


def _describe(features: dict[str, dict[str, Any]]) -> str:
    return str({k: tuple(f["shape"]) for k, f in features.items()})
