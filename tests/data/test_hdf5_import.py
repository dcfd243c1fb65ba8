"""ALOHA/ACT HDF5 import: library function and ``tvfdit convert``."""

from __future__ import annotations

from pathlib import Path

import av
import h5py
import numpy as np
import pytest

from tvfdit.cli import main
from tvfdit.data.errors import LengthMismatchError, NonFiniteValueError
from tvfdit.data.hdf5 import convert_hdf5, find_hdf5_files
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.units import UnitsError
from tvfdit.data.video import VideoEncoding
from tvfdit.runtime.robot import aloha_description

CAMS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def write_episode(path: Path, seed: int, length: int, size=(24, 32), jpeg: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    data = {c: rng.integers(0, 256, (length, *size, 3), dtype=np.uint8) for c in CAMS}
    d = aloha_description()  # joints in rad, grippers 0..1: what convert's unit check expects
    low, high = np.asarray(d.joint_low), np.asarray(d.joint_high)
    data["qpos"] = rng.uniform(low, high, size=(length, 14)).astype(np.float32)
    data["action"] = rng.uniform(low, high, size=(length, 14)).astype(np.float32)
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = True
        for c in CAMS:
            if jpeg:
                f.create_dataset(f"/observations/images/{c}", data=_jpeg(data[c]))
            else:
                f.create_dataset(f"/observations/images/{c}", data=data[c])
        f.create_dataset("/observations/qpos", data=data["qpos"].astype(np.float64))
        f.create_dataset("/action", data=data["action"].astype(np.float64))
    return data


def _jpeg(frames: np.ndarray) -> np.ndarray:
    """ACT's compressed layout: JPEG bytes per frame, zero-padded to the longest -> (T, N) uint8."""
    ctx = av.CodecContext.create("mjpeg", "w")
    ctx.width, ctx.height, ctx.pix_fmt, ctx.time_base = frames.shape[2], frames.shape[1], "yuvj444p", 1
    ctx.options = {"qscale": "2"}
    bufs = [
        bytes(ctx.encode(av.VideoFrame.from_ndarray(f, format="rgb24").reformat(format="yuvj444p"))[0])
        for f in frames
    ]
    out = np.zeros((len(bufs), max(map(len, bufs))), np.uint8)
    for i, b in enumerate(bufs):
        out[i, : len(b)] = np.frombuffer(b, np.uint8)
    return out


def test_natural_file_order(tmp_path):
    for i in (10, 2, 1):
        write_episode(tmp_path / f"episode_{i}.hdf5", i, 3)
    assert [p.name for p in find_hdf5_files(tmp_path)] == [
        "episode_1.hdf5",
        "episode_2.hdf5",
        "episode_10.hdf5",
    ]


def test_import_round_trip(tmp_path):
    src = tmp_path / "raw"
    src.mkdir()
    eps = [write_episode(src / f"episode_{i}.hdf5", i, n) for i, n in enumerate((9, 14))]
    out = convert_hdf5(
        src,
        tmp_path / "ds",
        fps=50,
        task="sort the tubes.",
        encoding=VideoEncoding(lossless=True),
        progress=False,
    )
    ds = LeRobotV3Dataset(out)
    assert ds.num_episodes == 2 and [ds.episode(e).length for e in (0, 1)] == [9, 14]
    assert ds.tasks == ["sort the tubes."] and ds.info["robot_type"] == "aloha" and ds.fps == 50
    assert ds.features["action"]["names"][6] == "left_gripper"
    for e, data in enumerate(eps):
        for c in CAMS:
            np.testing.assert_array_equal(
                ds.frames(f"observation.images.{c}", e, range(len(data[c]))), data[c]
            )
        np.testing.assert_array_equal(ds.episode_column("observation.state", e), data["qpos"])
        np.testing.assert_array_equal(ds.episode_column("action", e), data["action"])


def test_import_jpeg_compressed_images(tmp_path):
    data = write_episode(tmp_path / "episode_0.hdf5", 0, 5, jpeg=True)
    out = convert_hdf5(
        tmp_path / "episode_0.hdf5",
        tmp_path / "ds",
        task="t",
        encoding=VideoEncoding(lossless=True),
        progress=False,
    )
    got = LeRobotV3Dataset(out).frames("observation.images.cam_high", 0, range(5)).astype(int)
    assert got.shape == (5, 24, 32, 3)
    assert np.abs(got - data["cam_high"]).mean() < 12  # JPEG of noise at qscale 2


def test_cli_convert(tmp_path, capsys):
    write_episode(tmp_path / "a.hdf5", 0, 6)
    write_episode(tmp_path / "b.hdf5", 1, 4)
    rc = main(["convert", "--hdf5", str(tmp_path / "a.hdf5"), str(tmp_path / "b.hdf5"), "--out", str(tmp_path / "ds"),
               "--fps", "30", "--task", "open the lid."])  # fmt: skip
    assert rc == 0 and "2 episodes, 10 frames" in capsys.readouterr().out
    ds = LeRobotV3Dataset(tmp_path / "ds")
    assert ds.fps == 30 and ds.tasks == ["open the lid."]


def test_bad_files_name_the_file(tmp_path):
    write_episode(tmp_path / "ok.hdf5", 0, 6)
    with h5py.File(tmp_path / "short.hdf5", "w") as f:
        for c in CAMS:
            f.create_dataset(f"/observations/images/{c}", data=np.zeros((6, 24, 32, 3), np.uint8))
        f.create_dataset("/observations/qpos", data=np.zeros((6, 14)))
        f.create_dataset("/action", data=np.zeros((5, 14)))
    with pytest.raises(LengthMismatchError, match=r"short\.hdf5"):
        convert_hdf5(
            [tmp_path / "ok.hdf5", tmp_path / "short.hdf5"], tmp_path / "ds", task="t", progress=False
        )
    with h5py.File(tmp_path / "nan.hdf5", "w") as f:
        for c in CAMS:
            f.create_dataset(f"/observations/images/{c}", data=np.zeros((6, 24, 32, 3), np.uint8))
        f.create_dataset("/observations/qpos", data=np.zeros((6, 14)))
        f.create_dataset("/action", data=np.where(np.arange(6)[:, None] == 4, np.nan, np.zeros((6, 14))))
    with pytest.raises(NonFiniteValueError, match=r"nan.hdf5.*episode 0.*'action'.*frame 4"):
        convert_hdf5(tmp_path / "nan.hdf5", tmp_path / "ds2", task="t", progress=False)


def _with_gripper(path: Path, scale: float) -> None:
    """Rewrite an episode's grippers (columns 6 and 13) as ``scale`` times their 0..1 value."""
    with h5py.File(path, "r+") as f:
        for key in ("/observations/qpos", "/action"):
            v = f[key][()]
            v[:, [6, 13]] = np.linspace(0.0, 1.0, len(v))[:, None] * scale
            f[key][...] = v


def test_convert_refuses_grippers_in_micrometres_and_names_the_fix(tmp_path, capsys):
    write_episode(tmp_path / "a.hdf5", 0, 6)
    _with_gripper(tmp_path / "a.hdf5", 70000.0)
    args = ["convert", "--hdf5", str(tmp_path / "a.hdf5"), "--out", str(tmp_path / "ds"), "--task", "t"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "gripper values 0..70000" in err and "look like micrometres" in err
    assert "pass --gripper-range 0,70000" in err
    assert not (tmp_path / "ds").exists()  # refused before anything is written
    assert main([*args, "--gripper-range", "0,70000"]) == 0
    ds = LeRobotV3Dataset(tmp_path / "ds")
    for key in ("observation.state", "action"):  # mapped to 0..1, the joints as they were
        values = ds.episode_column(key, 0)
        np.testing.assert_allclose(values[:, [6, 13]], np.linspace(0.0, 1.0, 6)[:, None] * [1, 1], atol=1e-6)
    assert main(["convert", "--hdf5", str(tmp_path / "a.hdf5"), "--out", str(tmp_path / "ds2"), "--task", "t",
                 "--gripper-range", "0,70"]) == 2  # fmt: skip
    assert "check --gripper-range" in capsys.readouterr().err


def test_convert_refuses_joints_in_degrees(tmp_path):
    write_episode(tmp_path / "a.hdf5", 0, 6)
    with h5py.File(tmp_path / "a.hdf5", "r+") as f:
        action = f["/action"][()]
        joints = [i for i in range(14) if i not in (6, 13)]
        action[:, joints] = np.degrees(action[:, joints])  # the grippers stay 0..1
        f["/action"][...] = action
    with pytest.raises(UnitsError, match=r"a\.hdf5: action values of left_waist .* look like degrees"):
        convert_hdf5(tmp_path / "a.hdf5", tmp_path / "ds", task="t", progress=False,
                     description=aloha_description())  # fmt: skip


def test_convert_with_a_missing_path_is_one_line(tmp_path, capsys):
    args = ["convert", "--hdf5", str(tmp_path / "nope"), "--out", str(tmp_path / "ds"), "--task", "t"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nope: no such file or folder" in err and "Traceback" not in err
