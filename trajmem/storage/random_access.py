"""A second, random-access map of a memory-mapped key matrix, for gathers.

A search streams the keys once (the scan: sequential, the kernel's read-ahead helps) and then
gathers a few hundred rows per query for the canonical re-score. Through the same map every
gathered row pulls in the kernel's read-ahead window (megabytes per 8 KB row), so a re-score of
300 rows can read gigabytes from a cold file. The twin maps the same bytes of the same open file
advised ``MADV_RANDOM`` (read exactly the pages touched); the scan map keeps its default
advice. The twin is made from the file descriptor the loader holds (never by reopening the path:
the file there may have been replaced since), so it always shows the bytes the scan map shows.
Where the platform has no ``madvise`` there is no twin and gathers use the scan map.
"""

from __future__ import annotations

import mmap

import numpy as np

_TWIN = "_trajmem_random_access"


def attach_twin(a: np.memmap, fileno: int, offset: int) -> np.memmap:
    """Give ``a`` (a C-contiguous map of ``fileno`` at byte ``offset``) a read-only twin over
    the same bytes advised ``MADV_RANDOM``; returns ``a``."""
    if not hasattr(mmap, "MADV_RANDOM") or a.size == 0:
        return a
    base = offset - offset % mmap.ALLOCATIONGRANULARITY
    mm = mmap.mmap(fileno, offset - base + a.nbytes, access=mmap.ACCESS_READ, offset=base)
    mm.madvise(mmap.MADV_RANDOM)
    twin = np.frombuffer(mm, dtype=a.dtype, count=a.size, offset=offset - base).reshape(a.shape)
    twin.setflags(write=False)
    setattr(a, _TWIN, twin)
    return a


def random_access(a: np.ndarray) -> np.ndarray:
    """The array to gather rows of ``a`` from: its random-access twin where it has one (an
    HDF5 memory loaded memory-mapped), else ``a`` itself. Both hold the same values."""
    twin = getattr(a, _TWIN, None)
    return a if twin is None or twin.shape != a.shape else twin
