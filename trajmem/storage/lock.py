"""The writer lock of a memory on a local path: an exclusive OS lock (``filelock``, ``flock``
on POSIX) on a hidden sibling ``.<name>.lock``, taken before anything is written and held to
the commit. The OS drops it when its holder dies (``kill -9`` included), so a crash never
leaves a path locked for good. Readers take no lock: every commit is one atomic step.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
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


def _file_system_of(path: Path) -> str:
    """The type of the file system holding ``path`` (from ``/proc/mounts``; ``"unknown"``)."""
    try:
        best, kind = "", "unknown"
        target = os.path.realpath(path)
        for line in Path("/proc/mounts").read_text().splitlines():
            parts = line.split()
            mount = parts[1] if len(parts) >= 3 else ""
            inside = target == mount or target.startswith(mount.rstrip("/") + "/")
            if mount and inside and len(mount) > len(best):
                best, kind = mount, parts[2]
        return kind
    except OSError:
        return "unknown"


# POSIX record locks (lockf) belong to a process, not to a file descriptor: writers of one
# process are kept apart by a lock of the process per path as well
_PROCESS_LOCKS: dict[str, threading.Lock] = {}
_PROCESS_LOCKS_GUARD = threading.Lock()


@contextlib.contextmanager
def _record_lock(path: Path, wait: float) -> Iterator[None]:
    """The writer lock through ``fcntl.lockf`` (POSIX record locks: NFS and other file systems
    without ``flock`` have them), polled until ``wait`` seconds pass."""
    import errno
    import fcntl

    name = str(lock_path(path))
    with _PROCESS_LOCKS_GUARD:
        local = _PROCESS_LOCKS.setdefault(name, threading.Lock())
    if not local.acquire(timeout=wait if wait >= 0 else -1):
        raise ConcurrentWriteError(
            f"another writer has held the lock of {str(path)!r} ({name!r}) for {wait:g} s"
        )
    try:
        fd = os.open(name, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + wait
            while True:
                try:
                    fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as exc:
                    if exc.errno not in (errno.EACCES, errno.EAGAIN):
                        raise StorageError(
                            f"cannot lock {str(path)!r}: its file system ({_file_system_of(path)}) supports "
                            f"neither flock nor POSIX record locks ({exc.strerror}); save to a local disk"
                        ) from None
                    if time.monotonic() >= deadline:
                        raise ConcurrentWriteError(
                            f"another writer has held the lock of {str(path)!r} ({name!r}) for {wait:g} s"
                        ) from None
                    time.sleep(0.05)
            try:
                yield
            finally:
                fcntl.lockf(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
    finally:
        local.release()


@contextlib.contextmanager
def writer_lock(path: Path, *, timeout: float | None = None) -> Iterator[None]:
    """Hold the writer lock of ``path`` (waits up to ``timeout`` s, default
    ``$TRAJMEM_LOCK_TIMEOUT`` or 600, then raises :class:`ConcurrentWriteError`). On a file
    system without ``flock`` (``ENOSYS``: some network file systems) the lock is a POSIX record
    lock on the same file, never filelock's soft lock (which would take the empty lock file an
    earlier save left for a held lock); where neither exists, a :class:`StorageError` names the
    file system at once."""
    import errno

    from filelock import FileLock, Timeout

    if not path.parent.is_dir():
        raise StorageError(f"cannot save to {str(path)!r}: the directory {str(path.parent)!r} does not exist")
    wait = _timeout() if timeout is None else float(timeout)
    lock = FileLock(str(lock_path(path)), timeout=wait, fallback_to_soft=False)
    try:
        lock.acquire()
    except Timeout:
        raise ConcurrentWriteError(
            f"another writer has held the lock of {str(path)!r} ({str(lock_path(path))!r}) for {wait:g} s"
        ) from None
    except OSError as exc:
        if exc.errno == errno.ENOSYS:  # no flock here
            with _record_lock(path, wait):
                yield
            return
        raise StorageError(f"cannot take the writer lock of {str(path)!r} ({exc.strerror or exc})") from None
    try:
        yield
    finally:
        lock.release()
