"""A second, random-access map of a memory-mapped key matrix, for gathers.

A search streams the keys once (the scan: sequential, the kernel's read-ahead helps) and then
gathers a few hundred rows per query for the canonical re-score. Through the same map every
gathered row pulls in the kernel's read-ahead window (megabytes per 8 KB row), so a re-score of
300 rows can read gigabytes from a cold file. The twin maps the same bytes of the same open file
advised ``MADV_RANDOM`` (read exactly the pages touched); the scan map keeps its default
advice. An HDF5 memory gets its twin from the file descriptor the loader holds; a memory map
made elsewhere (``np.load(path, mmap_mode="r")``) gets one by opening its path again, but only
after checking in ``/proc/self/maps`` that the path still names the very file (device and inode)
that is mapped — a file replaced since would show other bytes. Where that cannot be checked, or
the platform has no ``madvise``, there is no twin and gathers use the scan map.
"""

from __future__ import annotations

import mmap
import os
import weakref
from pathlib import Path

import numpy as np

_TWIN = "_trajmem_random_access"


def attach_twin(a: np.memmap, fileno: int, offset: int) -> np.memmap:
    """Give ``a`` (a C-contiguous map of ``fileno`` at byte ``offset``) a read-only twin over
    the same bytes advised ``MADV_RANDOM``; returns ``a``."""
    if hasattr(mmap, "MADV_RANDOM") and a.size:
        setattr(a, _TWIN, _map(fileno, offset, a.dtype, a.shape))
    return a


#: the mmap behind each twin (and leading slice of one), by ``id``: ``(weakref, mmap, byte offset
#: of row 0)``; the twins stay plain ndarrays (ndarrays are unhashable: no WeakKeyDictionary)
_MAPS: dict[int, tuple[weakref.ref, mmap.mmap, int]] = {}


def _remember(a: np.ndarray, mm: mmap.mmap, start: int) -> np.ndarray:
    key = id(a)

    def forget(_: object) -> None:
        _MAPS.pop(key, None)

    _MAPS[key] = (weakref.ref(a, forget), mm, start)
    return a


def mapped(a: np.ndarray) -> bool:
    """Whether ``a`` is a random-access twin (of a file on disk) that :func:`prefetch` serves."""
    return _map_of(a) is not None


def _map_of(a: np.ndarray) -> tuple[mmap.mmap, int] | None:
    entry = _MAPS.get(id(a))
    if entry is None or entry[0]() is not a:
        return None
    return entry[1], entry[2]


def _map(fileno: int, offset: int, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """A read-only array over bytes ``offset..`` of open file ``fileno``, advised ``MADV_RANDOM``."""
    count = int(np.prod(shape, dtype=np.int64))
    base = offset - offset % mmap.ALLOCATIONGRANULARITY
    mm = mmap.mmap(
        fileno, offset - base + count * np.dtype(dtype).itemsize, access=mmap.ACCESS_READ, offset=base
    )
    mm.madvise(mmap.MADV_RANDOM)
    twin = np.frombuffer(mm, dtype=dtype, count=count, offset=offset - base).reshape(shape)
    twin.setflags(write=False)
    return _remember(twin, mm, offset - base)


#: row ranges closer than this many bytes are asked for as one range
_COALESCE = 64 << 10


def prefetch(a: np.ndarray, rows: np.ndarray) -> int:
    """Ask the kernel to read the pages of ``rows`` (sorted distinct row numbers) of a
    random-access twin now, all at once (``MADV_WILLNEED``: asynchronous, so the reads of a
    cold gather overlap instead of following one another). A no-op for any other array.
    Returns the number of ranges asked for."""
    found = _map_of(a)
    if found is None or not len(rows) or not hasattr(mmap, "MADV_WILLNEED") or a.ndim != 2:
        return 0
    mm, start = found
    row = a.shape[1] * a.itemsize
    page = mmap.PAGESIZE
    lo = start + rows.astype(np.int64) * row
    hi = lo + row
    lo -= lo % page
    # coalesce ranges whose gap is small: one madvise per run of nearby rows
    cut = np.flatnonzero(lo[1:] - hi[:-1] > _COALESCE) + 1
    starts, ends = lo[np.r_[0, cut]], hi[np.r_[cut - 1, len(hi) - 1]]
    for s, e in zip(starts.tolist(), ends.tolist()):
        try:
            mm.madvise(mmap.MADV_WILLNEED, s, min(e, len(mm)) - s)
        except (OSError, ValueError):  # advice only: a refusal changes no result
            return 0
    return len(starts)


def random_access(a: np.ndarray) -> np.ndarray:
    """The array to gather rows of ``a`` from: its random-access twin where it has one or one
    can be made safely (see the module docstring), else ``a`` itself. Both hold the same values.
    Looks at ``/proc/self/maps`` for arrays that do not own their data: cache the result."""
    twin = getattr(a, _TWIN, None)
    if twin is None:
        twin = _twin_of_owner(a)
    if twin is None and a.base is not None and a.size and a.flags.c_contiguous:
        twin = _twin_by_path(a)
    return a if twin is None or twin.shape != a.shape else twin


def _twin_of_owner(a: np.ndarray) -> np.ndarray | None:
    """The leading rows of the twin of the array ``a`` is a leading slice of (a memory's rows in
    a room with capacity: ``base[:n]``), or ``None``."""
    owner = a.base
    for _ in range(4):
        if owner is None or not isinstance(owner, np.ndarray):
            return None
        twin = getattr(owner, _TWIN, None)
        if twin is not None:
            same = (
                a.ndim == owner.ndim
                and a.shape[1:] == owner.shape[1:]
                and len(a) <= len(owner)
                and a.dtype == owner.dtype
                and a.flags.c_contiguous
                and a.ctypes.data == owner.ctypes.data
            )
            if not same:
                return None
            found = _map_of(twin)  # every twin is made by _map, which remembers its mmap
            return _remember(twin[: len(a)], *found) if found is not None else twin[: len(a)]
        owner = owner.base
    return None


def _mapped_file(address: int) -> tuple[int, int, int, str] | None:
    """``(device, inode, file offset, path)`` of the file mapping holding ``address``
    (``/proc/self/maps``), or ``None`` (anonymous memory, no ``/proc``)."""
    try:
        lines = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        parts = line.split(maxsplit=5)
        lo, hi = (int(x, 16) for x in parts[0].split("-"))
        if lo <= address < hi:
            if len(parts) < 6 or int(parts[4]) == 0 or not parts[5].startswith("/"):
                return None
            major, minor = (int(x, 16) for x in parts[3].split(":"))
            return os.makedev(major, minor), int(parts[4]), int(parts[2], 16) + address - lo, parts[5]
    return None


def _twin_by_path(a: np.ndarray) -> np.ndarray | None:
    if not hasattr(mmap, "MADV_RANDOM"):
        return None
    where = _mapped_file(int(a.ctypes.data))
    if where is None:
        return None
    dev, ino, offset, path = where
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if (st.st_dev, st.st_ino) != (dev, ino) or st.st_size < offset + a.nbytes:
            return None  # the path names another file now (replaced since it was mapped)
        return _map(fd, offset, a.dtype, a.shape)
    finally:
        os.close(fd)


def _file_map(a: np.ndarray) -> tuple[mmap.mmap, bool] | None:
    """The ``mmap`` behind ``a`` (walking its bases) and whether it is shared (not
    copy-on-write), or ``None`` for memory that is no file map."""
    found = _map_of(a)
    if found is not None:
        return found[0], True  # a twin: read-only, shared
    obj: object = a
    for _ in range(8):
        mm = getattr(obj, "_mmap", None) if isinstance(obj, np.memmap) else None
        if isinstance(mm, mmap.mmap):
            return mm, getattr(obj, "mode", "c") != "c"  # numpy's modes: r, r+, w+, c
        if isinstance(obj, mmap.mmap):
            return obj, False  # who made it (and whether it is private) is unknown: keep it
        obj = getattr(obj, "base", None)
        if obj is None:
            return None
    return None


def file_mapped(a: np.ndarray) -> bool:
    """Whether ``a`` lives in a map of a file (its pages are the file's, not anonymous memory)."""
    return _file_map(a) is not None


def release(a: np.ndarray) -> int:
    """Drop this process's resident pages of the file-mapped array ``a`` and of its
    random-access twin (``MADV_DONTNEED`` on the whole map): the values stay in the file and the
    kernel's page cache, and the next read maps them in again. A process whose resident size is
    watched (a Dask worker's memory limit counts mapped file pages) holds a searched memory-mapped
    memory without it counting. Copy-on-write maps (whose changes live only in this process) and
    arrays that are no file map are left alone. Returns the bytes advised."""
    if not hasattr(mmap, "MADV_DONTNEED"):
        return 0
    done, seen = 0, set()
    twin = getattr(a, _TWIN, None)
    if twin is None:
        twin = _twin_of_owner(a)  # only a twin already made: a fresh one has no pages to drop
    for arr in [a] if twin is None else [a, twin]:
        found = _file_map(arr)
        if found is None or not found[1] or id(found[0]) in seen:
            continue
        mm = found[0]
        seen.add(id(mm))
        try:
            mm.madvise(mmap.MADV_DONTNEED)
            done += len(mm)
        except (OSError, ValueError):  # advice only: a refusal changes no value
            continue
    return done
