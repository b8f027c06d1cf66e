"""Spill files: unlinked files on disk that hold arrays too large for RAM, memory-mapped.

A spill file lives in ``$TRAJMEM_SPILL``, else ``<cache directory>/spill``
(:func:`trajmem.cache.cache_root`) — a disk, not a RAM-backed ``/tmp``. It is unlinked before
its first byte is written (only the mapping holds it), so nothing is left behind on any exit,
a kill -9 included. Its blocks are allocated when it is made (``posix_fallocate``), so a full
disk is a :class:`StorageError` then, never a ``SIGBUS`` when a mapped page is first written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .random_access import attach_twin
from .schema import StorageError


def spill_directory() -> Path:
    """``$TRAJMEM_SPILL``, else ``<cache directory>/spill`` (not created)."""
    from ..cache import cache_root

    env = os.environ.get("TRAJMEM_SPILL")
    return Path(env) if env else cache_root() / "spill"


def spill_array(shape: tuple[int, ...], dtype: np.dtype | str, what: str) -> np.memmap:
    """A writable ``np.memmap`` of ``shape`` and ``dtype`` on an unlinked spill file (zeros, its
    blocks allocated). ``what`` names the array in the error raised where the directory cannot
    take it."""
    d = spill_directory()
    nbytes = max(1, int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=d, prefix="trajmem-spill-") as f:
            if hasattr(os, "posix_fallocate"):
                os.posix_fallocate(f.fileno(), 0, nbytes)
            else:  # pragma: no cover - not Linux
                f.truncate(nbytes)
            out = np.memmap(f, dtype=dtype, mode="r+", shape=shape)
            # gathers read through a twin advised MADV_RANDOM (no read-ahead per gathered row)
            return attach_twin(out, f.fileno(), 0)
    except OSError as exc:
        raise StorageError(
            f"cannot spill {what} ({nbytes / 1e9:.2f} GB) to {str(d)!r} ({exc.strerror or exc}); set "
            "TRAJMEM_SPILL to a directory with room"
        ) from None
