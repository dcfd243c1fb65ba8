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
