"""Durable file writes: a file or a directory appears whole or not at all, also after a power cut.

:func:`atomic_write` writes a temporary file beside the target, fsyncs it, renames it over the target
and fsyncs the directory, so a crash leaves the old file or the new one, never a part. :func:`replace_dir`
does the same for a finished directory: its files and folders are fsynced, an old target is renamed
aside, the new one renamed in, the parent fsynced, and only then is the old one deleted; if the new one
cannot be moved in, the old one is put back. The bottom floor: standard library only.

What a killed writer leaves (a SIGKILL runs no cleanup) carries the writer's process id: a temporary
file ``.NAME.tmp-PID`` (:func:`temporary_path`) and a folder being built ``.NAME.partial-PID-XXXXXXXX``
(:func:`partial_path`). :func:`sweep_leftovers`, called by each writer as it starts, removes those of
processes that no longer run, with a log line. The test is the process id, not the age: a concurrent
writer that started before this process has leftovers older than this process, and they are in use.
A leftover with this process's own id that predates it is stale too (a process id reused after a
restart, as each run of a container gets the same one). A damaged file a reader finds is moved
aside (:func:`set_aside`), never deleted.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import time
import uuid
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

Content = bytes | str | Callable[[IO[bytes]], Any]

log = logging.getLogger(__name__)

REJECTED = "rejected"  # the folder beside a damaged file that set_aside moves it to
# what reading a damaged zip member raises (bad CRC-32, bad deflate stream, a bad .npy header, cut short)
ZIP_READ_ERRORS = (zipfile.BadZipFile, zlib.error, ValueError, EOFError)
_LEFTOVER = re.compile(r"\.(?P<name>.+)\.(?:tmp-(?P<tmp>\d+)|partial-(?P<partial>\d+)-[0-9a-f]{8})")
_OLD_PARTIAL = re.compile(r"\..+\.partial-[0-9a-f]{8}")  # before partial names carried a process id
_STARTED = time.time()  # no file this module writes predates its import
_CLOCK_SLACK_S = 2.0  # coarse file-system timestamps


def fsync_file(path: Path) -> None:
    """Make a file's bytes durable."""
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (a rename, a new file) durable; a no-op where the OS cannot."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # e.g. Windows: directories cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file and directory under ``root`` (files first, then their directories)."""
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            fsync_file(Path(dirpath) / name)
    for dirpath, _, _ in os.walk(root, topdown=False):
        fsync_dir(Path(dirpath))


def temporary_path(path: Path) -> Path:
    """Where :func:`atomic_write` builds ``path``: a hidden name beside it, unique to this process."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def partial_path(path: Path) -> Path:
    """Where a folder meant to become ``path`` is built: a hidden name beside it, unique to this
    process and call."""
    return path.with_name(f".{path.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _writer_gone(pid: int, mtime: float) -> bool:
    """Whether no running process can still be writing a leftover of process ``pid`` last modified at
    ``mtime``: ``pid`` does not run, or it is this process and the leftover predates it."""
    if pid == os.getpid():
        return mtime < _STARTED - _CLOCK_SLACK_S
    if os.name != "posix":  # no harmless probe: os.kill would end the process
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's process: it runs
        return False
    except (OverflowError, ValueError):  # no such process id at all
        return True
    return False


def sweep_leftovers(
    folder: str | os.PathLike, name: str | None = None, recursive: bool = False
) -> list[Path]:
    """Remove the temporary files and partial folders in ``folder`` (of the target ``name`` only, if
    given; in its subfolders too if ``recursive``) whose writer no longer runs; log each. Returns them.
    One that cannot be removed is logged and left."""
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for dirpath, dirnames, filenames in os.walk(folder):
        for entry in (*dirnames, *filenames):
            m = _LEFTOVER.fullmatch(entry)
            path = Path(dirpath) / entry
            if m is None or (name is not None and m["name"] != name):
                if _OLD_PARTIAL.fullmatch(entry) and (name is None or entry.startswith(f".{name}.")):
                    log.warning(
                        "kept %s: a partial folder of an earlier tvfdit, whose writer cannot be told; "
                        "delete it if nothing writes there now", path,
                    )  # fmt: skip
                continue
            pid = int(m["tmp"] or m["partial"])
            try:
                if not _writer_gone(pid, path.lstat().st_mtime):
                    continue
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path)
                else:
                    path.unlink()
            except FileNotFoundError:
                continue
            except OSError as e:
                log.warning("could not remove %s, left by process %d that no longer runs: %s", path, pid, e)
                continue
            log.warning("removed %s, left by process %d that no longer runs (a killed write)", path, pid)
            removed.append(path)
        dirnames[:] = [d for d in dirnames if recursive and _LEFTOVER.fullmatch(d) is None]
    return removed


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path for the caller to write ``path``'s new content to (e.g. a memory map); on a
    clean exit it is fsynced and renamed over ``path`` and the directory fsynced, on an exception it is
    deleted and ``path`` is left as it was."""
    path = Path(path)
    tmp = temporary_path(path)
    sweep_leftovers(path.parent, path.name)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)


def atomic_write(path: str | os.PathLike, content: Content) -> None:
    """Write ``content`` to ``path`` durably: bytes, text (UTF-8), or a function that writes to the
    open binary file. ``path`` holds the old content or the new, whole, whatever happens meanwhile."""
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        if callable(content):
            content(f)
        else:
            f.write(content.encode() if isinstance(content, str) else content)


def write_json(path: str | os.PathLike, data: Any, indent: int = 2) -> None:
    """:func:`atomic_write` of ``data`` as JSON."""
    atomic_write(path, json.dumps(data, indent=indent))


def manifest_changes(path: str | os.PathLike, manifest: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Write ``manifest`` to ``path`` (JSON) if there is none yet; else the keys whose stored value
    differs from ``manifest``'s, ``{key: (stored, given)}`` (empty: the same settings)."""
    path = Path(path)
    if not path.exists():
        write_json(path, manifest)
        return {}
    old = json.loads(path.read_text())
    return {k: (old.get(k), v) for k, v in manifest.items() if old.get(k) != v}


def replace_dir(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Move the finished directory ``src`` to ``dst`` (same file system), replacing an old ``dst``.

    ``src``'s files and folders are fsynced first. An old ``dst`` is renamed aside
    (``.NAME.old-XXXXXXXX``) and deleted only once ``src`` is in place and the parent fsynced; if ``src``
    cannot be moved in, the old one is renamed back. An interruption leaves one of the two whole.
    """
    src, dst = Path(src), Path(dst)
    fsync_tree(src)
    if not dst.exists():
        os.replace(src, dst)
        fsync_dir(dst.parent)
        return
    old = dst.with_name(f".{dst.name}.old-{uuid.uuid4().hex[:8]}")
    os.replace(dst, old)
    try:
        os.replace(src, dst)
    except BaseException:
        os.replace(old, dst)
        raise
    fsync_dir(dst.parent)
    shutil.rmtree(old, ignore_errors=True)


def set_aside(path: str | os.PathLike, why: str) -> Path:
    """Move the damaged file ``path`` into the folder ``rejected/`` beside it (a free name there: a
    number before the suffix if the name is taken) and log it with ``why``; returns the new path."""
    path = Path(path)
    dest = move_to(path, path.parent / REJECTED)
    log.warning("set aside %s (%s) as %s; it is no longer counted", path, why, dest)
    return dest


def move_to(path: Path, folder: Path) -> Path:
    """Move ``path`` into ``folder`` (created) under its name, or ``STEM.N.SUFFIX`` if that is taken."""
    folder.mkdir(parents=True, exist_ok=True)
    dest = folder / path.name
    n = 0
    while dest.exists():
        n += 1
        dest = folder / f"{path.stem}.{n}{path.suffix}"
    os.replace(path, dest)
    fsync_dir(folder)
    fsync_dir(path.parent)
    return dest


def zip_damage(path: str | os.PathLike, members: Iterable[str] = ()) -> str | None:
    """What is wrong with the zip file (e.g. an ``.npz``) ``path``, None if nothing seen: it must open
    (its central directory, at the end, is what a truncation cuts off) and hold ``members``. Reads the
    directory only; a damaged member's bytes show when it is read (bad CRC-32)."""
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, EOFError, ValueError) as e:
        return f"not a whole zip file: {e}"
    missing = sorted(set(members) - names)
    return f"lacks {missing}" if missing else None
