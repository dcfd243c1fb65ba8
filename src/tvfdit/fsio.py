"""Durable file writes: a file or a directory appears whole or not at all, also after a power cut.

:func:`atomic_write` writes a temporary file beside the target, fsyncs it, renames it over the target
and fsyncs the directory, so a crash leaves the old file or the new one, never a part. :func:`replace_dir`
does the same for a finished directory: its files and folders are fsynced, an old target is renamed
aside, the new one renamed in, the parent fsynced, and only then is the old one deleted; if the new one
cannot be moved in, the old one is put back. The bottom floor: standard library only.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

Content = bytes | str | Callable[[IO[bytes]], Any]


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


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path for the caller to write ``path``'s new content to (e.g. a memory map); on a
    clean exit it is fsynced and renamed over ``path`` and the directory fsynced, on an exception it is
    deleted and ``path`` is left as it was."""
    path = Path(path)
    tmp = temporary_path(path)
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
