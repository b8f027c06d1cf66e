"""Crash-safe file operations: temporary siblings, fsync, atomic replace, and :func:`write_file`,
the one helper every single-file writer of the library goes through."""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

TMP_TAG = ".trajmem-tmp-"


def fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system can fsync a directory
        fsync_path(path)


def fsync_tree(root: Path) -> None:
    for dirpath, _, files in os.walk(root):
        for f in files:
            fsync_path(Path(dirpath) / f)
        fsync_dir(Path(dirpath))


def temp_sibling(path: Path) -> Path:
    """A fresh name beside ``path`` that no reader will ever take for a memory."""
    return path.with_name(f".{path.name}{TMP_TAG}{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(path: Path) -> None:
    """Delete temporary siblings of ``path`` left by writers that died (never a live one's)."""
    prefix = f".{path.name}{TMP_TAG}"
    if not path.parent.exists():
        return
    for p in path.parent.iterdir():
        if not p.name.startswith(prefix):
            continue
        try:
            pid = int(p.name[len(prefix) :].split("-")[0])
        except ValueError:
            continue
        if pid != os.getpid() and _pid_alive(pid):
            continue
        if pid == os.getpid():
            continue
        with contextlib.suppress(OSError):
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def replace(src: Path, dst: Path) -> None:
    """Atomically put ``src`` at ``dst`` (same directory) and make the rename durable."""
    os.replace(src, dst)
    fsync_dir(dst.parent)


def write_file(path: str | Path, write: Callable[[Path], object]) -> None:
    """Put a file at ``path`` atomically: ``write(tmp)`` fills a fresh temporary sibling, which
    is synced and renamed over ``path``; a reader sees the old file or the new, never a part,
    and a failed or killed write leaves no temporary behind (a killed one's is removed by the
    next writer, :func:`remove_stale_temps`)."""
    path = Path(path)
    tmp = temp_sibling(path)  # process id and a random tag: unique across threads too
    try:
        write(tmp)
        fsync_path(tmp)
        replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | Path, text: str) -> None:
    """:func:`write_file` of a text (UTF-8)."""
    write_file(path, lambda p: p.write_text(text, encoding="utf-8"))
