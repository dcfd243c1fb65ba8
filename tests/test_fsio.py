import json
import os

import pytest

import tvfdit.fsio as fsio


class Crash(Exception):
    pass


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_crash_mid_write_leaves_the_old_file_whole_and_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    fsio.write_json(path, {"v": 1})

    def half_then_crash(f):
        f.write(b'{"v": 2, "tr')
        raise Crash

    with pytest.raises(Crash):
        fsio.atomic_write(path, half_then_crash)
    assert json.loads(path.read_text()) == {"v": 1} and _listing(tmp_path) == ["a.json"]
    with pytest.raises(Crash):
        fsio.atomic_write(tmp_path / "new.bin", half_then_crash)
    assert _listing(tmp_path) == ["a.json"]  # a new file is absent, not partial


def test_a_crash_before_the_rename_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.txt"
    fsio.atomic_write(path, "old")

    def no_rename(src, dst):
        raise Crash

    monkeypatch.setattr(fsio.os, "replace", no_rename)
    with pytest.raises(Crash):
        fsio.atomic_write(path, "new")
    assert path.read_text() == "old" and _listing(tmp_path) == ["a.txt"]


def test_bytes_text_and_writer_functions_are_written_whole(tmp_path):
    fsio.atomic_write(tmp_path / "b", b"\x00\x01")
    fsio.atomic_write(tmp_path / "t", "h\u00e9")
    fsio.atomic_write(tmp_path / "f", lambda f: f.write(b"xyz"))
    assert (tmp_path / "b").read_bytes() == b"\x00\x01" and (tmp_path / "t").read_text() == "h\u00e9"
    assert (tmp_path / "f").read_bytes() == b"xyz"
    fsio.write_json(tmp_path / "j", [1], indent=4)
    assert (tmp_path / "j").read_text() == json.dumps([1], indent=4)


def test_the_file_is_fsynced_before_the_rename_and_the_directory_after(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", "dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "file"))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("rename", os.path.basename(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(fsio.os, "fsync", fsync)
    monkeypatch.setattr(fsio.os, "replace", replace)
    fsio.atomic_write(tmp_path / "a", b"1")
    if not os.path.isdir("/proc/self/fd"):
        assert [e[0] for e in events] == ["fsync", "rename", "fsync"]
    else:
        assert events == [("fsync", "file"), ("rename", "a"), ("fsync", "dir")]


def test_replace_dir_fsyncs_the_new_tree_before_the_rename(tmp_path, monkeypatch):
    new = tmp_path / "new"
    (new / "sub").mkdir(parents=True)
    (new / "sub" / "x").write_text("x")
    events = []
    monkeypatch.setattr(fsio, "fsync_file", lambda p: events.append(("file", p.name)))
    monkeypatch.setattr(fsio, "fsync_dir", lambda p: events.append(("dir", p.name)))
    real_replace = os.replace
    monkeypatch.setattr(
        fsio.os, "replace", lambda a, b: (events.append(("rename", b.name)), real_replace(a, b))
    )
    fsio.replace_dir(new, tmp_path / "dst")
    assert events == [
        ("file", "x"),
        ("dir", "sub"),
        ("dir", "new"),
        ("rename", "dst"),
        ("dir", tmp_path.name),
    ]
    assert (tmp_path / "dst" / "sub" / "x").read_text() == "x" and _listing(tmp_path) == ["dst"]


def test_replace_dir_swaps_whole_and_deletes_the_old_one(tmp_path):
    (tmp_path / "dst").mkdir()
    (tmp_path / "dst" / "old").write_text("old")
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "fresh").write_text("new")
    fsio.replace_dir(tmp_path / "new", tmp_path / "dst")
    assert _listing(tmp_path) == ["dst"] and _listing(tmp_path / "dst") == ["fresh"]


def test_replace_dir_keeps_the_old_dir_when_the_new_one_fails_to_move_in(tmp_path, monkeypatch):
    (tmp_path / "dst").mkdir()
    (tmp_path / "dst" / "old").write_text("old")
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "fresh").write_text("new")
    real_replace = os.replace

    def replace(src, dst):
        if os.path.basename(src) == "new":
            raise Crash
        real_replace(src, dst)

    monkeypatch.setattr(fsio.os, "replace", replace)
    with pytest.raises(Crash):
        fsio.replace_dir(tmp_path / "new", tmp_path / "dst")
    assert _listing(tmp_path) == ["dst", "new"]  # the old one back in place, nothing aside
    assert (tmp_path / "dst" / "old").read_text() == "old" and _listing(tmp_path / "new") == ["fresh"]


def test_manifest_changes_writes_once_then_names_the_changed_keys(tmp_path) -> None:
    import json

    from tvfdit.fsio import manifest_changes

    path = tmp_path / "manifest.json"
    assert manifest_changes(path, {"task": "a", "size": 64}) == {}  # written
    assert json.loads(path.read_text()) == {"task": "a", "size": 64}
    assert manifest_changes(path, {"task": "a", "size": 64}) == {}
    assert manifest_changes(path, {"task": "a", "size": 32, "new": 1}) == {"size": (64, 32), "new": (None, 1)}
    assert json.loads(path.read_text()) == {"task": "a", "size": 64}  # never rewritten


def _dead_pid() -> int:
    """The id of a process that has ended (a child that exited and was reaped)."""
    import subprocess
    import sys

    p = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    return int(p.stdout)


def test_leftovers_of_processes_that_no_longer_run_are_swept_with_a_log_line(tmp_path, caplog):
    import logging
    import time

    dead, me = _dead_pid(), os.getpid()
    stale_tmp = tmp_path / f".a.json.tmp-{dead}"
    stale_dir = tmp_path / f".ds.partial-{dead}-0123abcd"
    (stale_dir / "meta").mkdir(parents=True)
    (stale_dir / "meta" / "info.json").write_text("{}")
    reused = tmp_path / f".b.json.tmp-{me}"  # this process's id, but older than it: a reused id
    live_tmp = tmp_path / f".c.json.tmp-{me}"  # this process is writing it
    live_dir = tmp_path / f".ds.partial-{me}-4567cdef"
    live_dir.mkdir()
    other = [tmp_path / "a.json", tmp_path / ".a.json.tmp-x", tmp_path / ".ds.partial-0badc0de"]
    for p in (stale_tmp, reused, live_tmp, *other[:2]):
        p.write_text("x")
    other[2].mkdir()
    hour_ago = time.time() - 3600
    os.utime(reused, (hour_ago, hour_ago))
    sub = tmp_path / "vision"
    sub.mkdir()
    nested = sub / f".episode_000001.npy.tmp-{dead}"
    nested.write_text("x")

    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        removed = fsio.sweep_leftovers(tmp_path)
    assert sorted(removed) == sorted([stale_tmp, stale_dir, reused])
    assert live_tmp.exists() and live_dir.exists() and all(p.exists() for p in other) and nested.exists()
    messages = [r.getMessage() for r in caplog.records]
    assert any(f"removed {stale_dir}, left by process {dead}" in m for m in messages)
    assert any(f"kept {other[2]}" in m for m in messages)  # an old partial name carries no process id
    assert fsio.sweep_leftovers(tmp_path, recursive=True) == [nested]


def test_a_sweep_for_one_name_leaves_the_others(tmp_path):
    dead = _dead_pid()
    mine, theirs = tmp_path / f".ds.partial-{dead}-0123abcd", tmp_path / f".ds2.partial-{dead}-0123abcd"
    mine.mkdir()
    theirs.mkdir()
    assert fsio.sweep_leftovers(tmp_path, "ds") == [mine] and theirs.exists()
    assert fsio.sweep_leftovers(tmp_path / "absent") == []


def test_an_atomic_write_sweeps_its_targets_stale_temporaries(tmp_path):
    dead = _dead_pid()
    stale, other = tmp_path / f".a.json.tmp-{dead}", tmp_path / f".b.json.tmp-{dead}"
    for p in (stale, other):
        p.write_text("half")
    fsio.write_json(tmp_path / "a.json", {"v": 1})
    assert not stale.exists() and other.exists()
    assert fsio.partial_path(tmp_path / "ds").name.startswith(f".ds.partial-{os.getpid()}-")


def test_set_aside_moves_a_damaged_file_to_rejected_under_a_free_name(tmp_path, caplog):
    import logging

    first, second = tmp_path / "episode_000000.npz", tmp_path / "rejected" / "episode_000000.npz"
    first.write_bytes(b"one")
    with caplog.at_level(logging.WARNING, logger="tvfdit.fsio"):
        assert fsio.set_aside(first, "cut short") == second
    first.write_bytes(b"two")
    assert fsio.set_aside(first, "cut short").name == "episode_000000.1.npz"
    assert second.read_bytes() == b"one" and not first.exists()
    assert f"set aside {first} (cut short)" in caplog.records[0].getMessage()
    assert fsio.zip_damage(second) is not None
