"""The writer lock of a memory on a local path: an exclusive OS lock (``filelock``, ``flock``
on POSIX) on a hidden sibling ``.<name>.lock``, taken before anything is written and held to
the commit. The OS drops it when its holder dies (``kill -9`` included), so a crash never
leaves a path locked for good. Readers take no lock: every commit is one atomic step.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from ..errors import ConcurrentWriteError, StorageError

DEFAULT_TIMEOUT_S = 600.0


def lock_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.lock")


def _timeout() -> float:
    try:
        return float(os.environ.get("TRAJMEM_LOCK_TIMEOUT", DEFAULT_TIMEOUT_S))
    except ValueError:
        return DEFAULT_TIMEOUT_S


@contextlib.contextmanager
def writer_lock(path: Path, *, timeout: float | None = None) -> Iterator[None]:
    """Hold the writer lock of ``path`` (waits up to ``timeout`` s, default
    ``$TRAJMEM_LOCK_TIMEOUT`` or 600, then raises :class:`ConcurrentWriteError`)."""
    from filelock import FileLock, Timeout

    if not path.parent.is_dir():
        raise StorageError(f"cannot save to {str(path)!r}: the directory {str(path.parent)!r} does not exist")
    wait = _timeout() if timeout is None else float(timeout)
    lock = FileLock(str(lock_path(path)), timeout=wait)
    try:
        lock.acquire()
    except Timeout:
        raise ConcurrentWriteError(
            f"another writer has held the lock of {str(path)!r} ({str(lock_path(path))!r}) for {wait:g} s"
        ) from None
    except OSError as exc:
        raise StorageError(f"cannot take the writer lock of {str(path)!r} ({exc.strerror or exc})") from None
    try:
        yield
    finally:
        lock.release()
