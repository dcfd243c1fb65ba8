"""A damaged staged episode (a truncated or corrupted ``.npz``) is named in a log line and moved to
``rejected/`` in the staging folder, never deleted, and the recording goes on without it: a rerun
appends after the good episodes."""

from __future__ import annotations

import logging
import struct
import zipfile
from pathlib import Path

import numpy as np

from tvfdit.data.lerobot_v3 import LeRobotV3Dataset
from tvfdit.robots.recorder import Recorder, RecorderConfig
from tvfdit.robots.staging import staged_episodes

from .teleop_fakes import FakeTeleop


def _config(root: Path, episodes: int, seconds: float) -> RecorderConfig:
    kw = {"auto": True, "realtime": False, "display": False}
    return RecorderConfig(root / "ds", "pick up the tube", episodes, max_episode_s=seconds, **kw)


def _quit_at_once(dataset: Path):
    """A session that opens the staging folder and keeps nothing."""
    return Recorder(FakeTeleop(), RecorderConfig(dataset, "t", 1, display=False), keys=lambda: ["q"]).run()


def _logged(caplog, *parts: str) -> bool:
    return any(all(p in r.getMessage() for p in parts) for r in caplog.records)


def _truncate(path: Path) -> bytes:
    cut = path.read_bytes()[: path.stat().st_size // 2]
    path.write_bytes(cut)
    return cut


def _corrupt_member(path: Path, member: str) -> None:
    """Flip a byte in the middle of ``member``'s compressed data: the zip directory stays whole."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    raw[start + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_a_truncated_staged_episode_is_set_aside_and_a_rerun_appends(tmp_path, caplog):
    config = _config(tmp_path, 2, 0.2)
    Recorder(FakeTeleop(), config).run()
    second = LeRobotV3Dataset(config.dataset).episode_column("action", 1).copy()
    damaged = config.staging / "episode_000000.npz"
    cut = _truncate(damaged)

    rerun = FakeTeleop()
    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        summary = Recorder(rerun, _config(tmp_path, 1, 0.1)).run()
    rejected = config.staging / "rejected" / "episode_000000.npz"
    assert rejected.read_bytes() == cut and not damaged.exists()  # moved, not deleted
    assert _logged(caplog, str(damaged), "not a whole zip file")
    assert summary.kept == [2] and summary.total_episodes == 2  # appended; the damaged one not counted
    assert staged_episodes(config.staging) == [1, 2]
    ds = LeRobotV3Dataset(config.dataset)
    assert ds.num_episodes == 2 and [ds.episode(e).length for e in (0, 1)] == [10, 5]
    np.testing.assert_array_equal(ds.episode_column("action", 0), second)
    np.testing.assert_array_equal(ds.episode_column("action", 1), np.stack([a for _, a in rerun.logs[1]]))


def test_a_staged_episode_damaged_inside_is_set_aside_when_read(tmp_path, caplog):
    config = _config(tmp_path, 2, 0.2)
    Recorder(FakeTeleop(), config).run()
    _corrupt_member(config.staging / "episode_000001.npz", "image.top.npy")  # the directory is whole
    (config.staging / "rejected").mkdir()
    (config.staging / "rejected" / "episode_000001.npz").write_bytes(b"an earlier one")

    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        summary = Recorder(FakeTeleop(), _config(tmp_path, 1, 0.1)).run()
    # set aside under a free name: the one already there is kept
    assert (config.staging / "rejected" / "episode_000001.npz").read_bytes() == b"an earlier one"
    assert (config.staging / "rejected" / "episode_000001.1.npz").exists()
    assert _logged(caplog, "episode_000001.npz (unreadable")
    assert summary.kept == [2] and summary.total_episodes == 2
    assert LeRobotV3Dataset(config.dataset).num_episodes == 2


def test_a_session_that_keeps_nothing_keeps_the_set_aside_episodes(tmp_path):
    config = _config(tmp_path, 1, 0.1)
    Recorder(FakeTeleop(), config).run()
    _truncate(config.staging / "episode_000000.npz")
    assert _quit_at_once(config.dataset).total_episodes == 0
    assert (config.staging / "rejected" / "episode_000000.npz").exists()  # the staging folder stays


def test_the_temporary_file_of_a_killed_staging_thread_is_swept_on_the_next_run(tmp_path, caplog):
    config = _config(tmp_path, 1, 0.1)
    Recorder(FakeTeleop(), config).run()
    dead = 2**22 + 1  # above any Linux pid_max: no such process
    stale = config.staging / f".episode_000001.npz.tmp-{dead}"
    stale.write_bytes(b"half an episode")
    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        _quit_at_once(config.dataset)
    assert not stale.exists() and _logged(caplog, f"removed {stale}")
