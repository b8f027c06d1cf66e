"""The compiled gather-and-dot of the canonical re-score (``_kernels.c``), when it was built.

``pip install`` compiles it where a C compiler is found (``setup.py``, optional); without it
:func:`gather_dot64` returns ``None`` and the callers use numpy. Both give the same canonical
scores: the float64 sums differ only in their order, and :func:`~trajmem.index.rounding.
correctly_rounded` rounds either to the float32 of the exact inner product.
"""

from __future__ import annotations

import ctypes
import os

import numpy as np

_LIB = None
_EACH = None  # trajmem_gather_dot64_each (absent from a kernel compiled before it existed)
_ROUND = None  # trajmem_round_each (likewise)
_LOADED = False


def _lib():
    global _LIB, _EACH, _ROUND, _LOADED
    if not _LOADED:
        _LOADED = True
        if os.environ.get("TRAJMEM_NO_KERNELS"):
            return None
        try:
            from . import _kernels
        except ImportError:
            return None
        lib = ctypes.CDLL(_kernels.__file__)
        fn = lib.trajmem_gather_dot64
        p, i64 = ctypes.c_void_p, ctypes.c_int64
        fn.argtypes = [p, i64, p, i64, p, i64, p]
        fn.restype = ctypes.c_int
        _LIB = fn
        each = getattr(lib, "trajmem_gather_dot64_each", None)
        if each is not None:
            each.argtypes = [p, i64, p, i64, i64, p, p]
            each.restype = ctypes.c_int
            _EACH = each
        rnd = getattr(lib, "trajmem_round_each", None)
        if rnd is not None:
            rnd.argtypes = [p, i64, i64, p, p, p]
            rnd.restype = ctypes.c_int64
            _ROUND = rnd
    return _LIB


def status() -> str:
    """One line: whether the compiled re-score kernel is active, and if not, why."""
    if os.environ.get("TRAJMEM_NO_KERNELS"):
        return "off (TRAJMEM_NO_KERNELS is set): numpy re-score"
    if available():
        return "compiled (trajmem/index/_kernels.c)"
    return "not built (no C compiler when trajmem was installed): numpy re-score, same results"


def available() -> bool:
    """Whether the compiled kernel is there (and not switched off by ``TRAJMEM_NO_KERNELS``)."""
    return _lib() is not None


def gather_dot64(keys: np.ndarray, rows: np.ndarray, queries64: np.ndarray) -> np.ndarray | None:
    """float64 scores ``(len(rows), len(queries64))`` of the float32 rows ``keys[rows]`` against
    float64 queries ``(nq, d)``, or ``None`` where the kernel is missing or ``keys`` is not a
    C-contiguous float32 array (the caller then uses numpy). A row number outside the keys
    raises ``IndexError`` (the C code reads no bounds). Releases the GIL while it runs."""
    fn = _lib()
    if fn is None or keys.dtype != np.float32 or keys.ndim != 2 or not keys.flags.c_contiguous:
        return None
    rows = np.ascontiguousarray(rows, np.int64)
    if len(rows) and (int(rows.min()) < 0 or int(rows.max()) >= len(keys)):  # C reads no bounds
        bad = int(rows.min()) if int(rows.min()) < 0 else int(rows.max())
        raise IndexError(f"row {bad} is outside the {len(keys)} rows of the keys")
    q = np.ascontiguousarray(queries64, np.float64)
    if q.ndim != 2 or q.shape[1] != keys.shape[1]:
        raise ValueError(f"queries must have shape (nq, {keys.shape[1]}), got {q.shape}")
    out = np.empty((len(rows), len(q)), np.float64)
    if len(rows) and len(q):
        d = keys.shape[1]
        fn(keys.ctypes.data, d, rows.ctypes.data, len(rows), q.ctypes.data, len(q), out.ctypes.data)
    return out


def gather_dot64_each(keys: np.ndarray, rows: np.ndarray, queries64: np.ndarray) -> np.ndarray | None:
    """float64 scores ``(nq, m)`` of each query ``queries64[j] (d,)`` against its own float32
    rows ``keys[rows[j]]`` (``rows (nq, m)``: a batch's shortlists as one matrix), or ``None``
    where :func:`gather_dot64` would be (the caller then goes query by query). Row numbers must
    lie inside the keys (``IndexError`` otherwise). Releases the GIL while it runs."""
    fn = _lib()
    if fn is None or keys.dtype != np.float32 or keys.ndim != 2 or not keys.flags.c_contiguous:
        return None
    rows = np.ascontiguousarray(rows, np.int64)
    q = np.ascontiguousarray(queries64, np.float64)
    if rows.ndim != 2 or q.ndim != 2 or len(q) != len(rows) or q.shape[1] != keys.shape[1]:
        raise ValueError(
            f"rows (nq, m) and queries (nq, {keys.shape[1]}) must agree, got {rows.shape} and {q.shape}"
        )
    if rows.size and (int(rows.min()) < 0 or int(rows.max()) >= len(keys)):  # C reads no bounds
        bad = int(rows.min()) if int(rows.min()) < 0 else int(rows.max())
        raise IndexError(f"row {bad} is outside the {len(keys)} rows of the keys")
    out = np.empty(rows.shape, np.float64)
    if rows.size == 0:
        return out
    if _EACH is None:  # an older build of the kernel: one call per query
        for j in range(len(q)):
            fn(keys.ctypes.data, keys.shape[1], rows[j].ctypes.data, rows.shape[1], q[j].ctypes.data, 1,
               out[j].ctypes.data)  # fmt: skip
        return out
    _EACH(
        keys.ctypes.data,
        keys.shape[1],
        rows.ctypes.data,
        len(q),
        rows.shape[1],
        q.ctypes.data,
        out.ctypes.data,
    )
    return out


def round_each(scores64: np.ndarray, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The float32 roundings ``(B, m)`` of float64 sums ``scores64 (B, m)`` and the flat indices
    of those within ``eps[j]`` (per row, ``(B,)``) of a float32 rounding midpoint, where both
    ends of ``s ± eps`` round differently (only their exact sums decide); ``None`` where the
    kernel is missing (the caller uses numpy)."""
    if not available() or _ROUND is None:
        return None
    s64 = np.ascontiguousarray(scores64, np.float64)
    e = np.ascontiguousarray(eps, np.float64)
    if s64.ndim != 2 or e.shape != (len(s64),):
        raise ValueError(f"scores (B, m) and eps (B,) must agree, got {s64.shape} and {e.shape}")
    s32 = np.empty(s64.shape, np.float32)
    near = np.empty(s64.shape, np.uint8)
    count = _ROUND(
        s64.ctypes.data, s64.shape[0], s64.shape[1], e.ctypes.data, s32.ctypes.data, near.ctypes.data
    )
    return s32, (np.flatnonzero(near) if count else np.zeros(0, np.int64))
