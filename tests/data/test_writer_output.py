"""The writer never deletes its inputs or a folder that is not a dataset, and replaces a dataset whole."""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from tvfdit.cli import main
from tvfdit.data.errors import UnsafeOutputError
from tvfdit.data.hdf5 import convert_hdf5
from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature, video_feature


def write_episode(path: Path, length: int) -> None:
    """A minimal ALOHA/ACT HDF5 episode (one camera)."""
    with h5py.File(path, "w") as f:
        f.create_dataset("/observations/images/cam_high", data=np.zeros((length, 8, 8, 3), np.uint8))
        f.create_dataset("/observations/qpos", data=np.zeros((length, 14)))
        f.create_dataset("/action", data=np.zeros((length, 14)))


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _write(root: Path, n_episodes: int, **kw) -> Path:
    feats = {"observation.images.cam_high": video_feature(16, 16), "action": vector_feature(2)}
    with LeRobotV3Writer(root, 50, feats, **kw) as w:
        for ep in range(n_episodes):
            frames = np.full((4, 16, 16, 3), 10 * ep, np.uint8)
            w.add_episode({"observation.images.cam_high": frames, "action": np.zeros((4, 2))}, task="t")
    return root


def test_convert_into_its_own_input_keeps_the_input(tmp_path, capsys):
    raw = tmp_path / "D"
    raw.mkdir()
    for i in range(2):
        write_episode(raw / f"episode_{i}.hdf5", 3)
    before = _snapshot(raw)
    assert main(["convert", "--hdf5", str(raw), "--out", str(raw), "--overwrite", "--task", "t"]) == 2
    err = capsys.readouterr().err  # one line naming the problem and the fix, no traceback
    assert re.search(r"tvfdit convert: error: the output .*D is the input .*D.*outside the inputs", err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert _snapshot(raw) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D"]  # no partial folder left beside it
    # one episode file of D as input, D as output: the output contains the input
    with pytest.raises(UnsafeOutputError, match=r"contains the input .*episode_0\.hdf5"):
        convert_hdf5(raw / "episode_0.hdf5", raw, task="t", overwrite=True, progress=False)
    with pytest.raises(UnsafeOutputError, match=r"lies inside the input"):
        convert_hdf5(raw, raw / "ds", task="t", overwrite=True, progress=False)
    assert _snapshot(raw) == before


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    home = tmp_path / "home"
    (home / "meta").mkdir(parents=True)
    (home / "notes.txt").write_text("keep me")
    before = _snapshot(home)
    with pytest.raises(UnsafeOutputError, match=r"refusing to replace .*home: it holds \['notes\.txt'\]"):
        _write(home, 1, overwrite=True)
    assert _snapshot(home) == before
    (home / "notes.txt").unlink()  # only meta/ left, but no info.json: still not a dataset
    with pytest.raises(UnsafeOutputError, match=r"info\.json is missing or unreadable"):
        _write(home, 1, overwrite=True)
    with pytest.raises(UnsafeOutputError, match="not empty; pass overwrite"):
        _write(home, 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home"]


def test_overwrite_replaces_a_previous_dataset(tmp_path):
    root = _write(tmp_path / "ds", 3)
    assert LeRobotV3Dataset(root).num_episodes == 3
    _write(root, 1, overwrite=True)
    ds = LeRobotV3Dataset(root)
    assert ds.num_episodes == 1 and ds.num_frames == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no old or partial copy left


def test_a_failed_write_leaves_the_old_dataset_whole(tmp_path):
    root = _write(tmp_path / "ds", 2)
    before = _snapshot(root)
    writer = LeRobotV3Writer(root, 50, {"action": vector_feature(2)}, overwrite=True)
    with pytest.raises(RuntimeError, match="interrupted"), writer as w:
        w.add_episode({"action": np.zeros((3, 2))}, task="t")
        assert LeRobotV3Dataset(root).num_episodes == 2  # the old dataset is untouched meanwhile
        raise RuntimeError("interrupted")
    assert _snapshot(root) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_an_empty_folder_or_a_mount_point_is_written_in_place(tmp_path, monkeypatch):
    root = tmp_path / "out"
    root.mkdir()
    writer = LeRobotV3Writer(root, 50, {"action": vector_feature(2)})
    with pytest.raises(RuntimeError, match="interrupted"), writer as w:
        w.add_episode({"action": np.zeros((3, 2))}, task="t")
        raise RuntimeError("interrupted")
    assert root.is_dir() and not any(root.iterdir())  # emptied again, not removed
    _write(root, 2)
    assert LeRobotV3Dataset(root).num_episodes == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # a mount point cannot be renamed: its old dataset is replaced in place
    import tvfdit.data.lerobot_v3_write as write

    monkeypatch.setattr(write.os.path, "ismount", lambda p: Path(p) == root)
    monkeypatch.setattr(write, "replace_dir", lambda *a: pytest.fail("a mount point was renamed"))
    _write(root, 1, overwrite=True)
    assert LeRobotV3Dataset(root).num_episodes == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_partial_folders_of_killed_writers_are_swept_when_the_next_one_starts(tmp_path, caplog):
    import logging
    import os
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from tvfdit.data.lerobot_v3_write import LeRobotV3Writer, vector_feature
        w = LeRobotV3Writer({str(tmp_path / "ds")!r}, 50, {{"action": vector_feature(2)}})
        w.add_episode({{"action": np.zeros((4, 2))}}, task="t")
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == -9, p.stderr
    (killed,) = tmp_path.glob(".ds.partial-*")  # a SIGKILL runs no cleanup
    live = tmp_path / f".ds.partial-{os.getpid()}-0123abcd"  # a writer of this process, at work
    live.mkdir()
    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        _write(tmp_path / "ds", 1)
    assert not killed.exists() and live.exists()
    assert any(f"removed {killed}, left by process " in r.getMessage() for r in caplog.records)
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == 1


def test_a_finished_dataset_that_cannot_replace_the_root_is_kept_under_a_name_no_sweep_removes(tmp_path):
    feats = {"action": vector_feature(2)}
    w = LeRobotV3Writer(tmp_path / "ds", 50, feats)
    w.add_episode({"action": np.zeros((4, 2))}, task="t")
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "thesis.tex").write_text("keep me")  # appeared while the episodes were written
    with pytest.raises(UnsafeOutputError, match=r"The finished dataset is kept in .*ds\.finished-"):
        w.finalize()
    (kept,) = tmp_path.glob("ds.finished-*")
    _write(tmp_path / "other", 1)
    with pytest.raises(UnsafeOutputError):
        LeRobotV3Writer(tmp_path / "ds", 50, feats)  # a later writer of the same root starts (and sweeps)
    assert LeRobotV3Dataset(kept).num_episodes == 1
