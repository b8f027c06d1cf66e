"""Input checks shared by every public entry point (private)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import (
    ConfigError,
    DtypeError,
    DuplicateIdError,
    EmptyInputError,
    InvalidKError,
    MetadataError,
    NonFiniteError,
    ShapeError,
)


def as_float_array(x: object, name: str, dtype: Any = np.float32) -> np.ndarray:
    """Convert ``x`` to a C-contiguous floating array, refusing non-numeric input.

    ``dtype=None`` keeps float32/float64 input as it is and widens anything else to float64.
    """
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise DtypeError(f"{name} cannot be read as a numeric array: {exc}") from None
    if arr.dtype == bool:
        raise DtypeError(f"{name} must be a real numeric array, got booleans (True/False are no metres)")
    if arr.dtype == object or arr.dtype.kind not in "iuf":
        raise DtypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if dtype is None:
        dtype = arr.dtype if arr.dtype in (np.float32, np.float64) else np.float64
    if np.dtype(dtype) == np.float32 and arr.dtype != np.float32 and arr.size:
        big = np.abs(arr[np.isfinite(arr)]) > np.finfo(np.float32).max
        if big.any():
            v = arr[np.isfinite(arr)][big][0]
            raise NonFiniteError(
                f"{name} holds {v!r}, beyond float32's range (±{np.finfo(np.float32).max:.3g}): "
                "it would become infinite"
            )
    return np.ascontiguousarray(arr, dtype=dtype)


def as_ids(ids: object, n: int, name: str = "ids") -> np.ndarray:
    """``(n,)`` unique int64 ids; integral floats accepted, anything that would wrap refused."""
    arr = np.asarray(ids)
    if arr.ndim != 1 or len(arr) != n:
        raise ShapeError(f"{name} must have shape ({n},), got shape {arr.shape}")
    if arr.dtype == bool:
        raise DtypeError(f"{name} must be integers, got booleans")
    if arr.dtype.kind == "f" and n and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
        if np.abs(arr).max() >= 2.0**63:
            raise DtypeError(f"{name} must fit in int64, got {arr[np.argmax(np.abs(arr))]!r}")
        arr = arr.astype(np.int64)
    if arr.dtype.kind not in "iu" and not (n == 0 and arr.dtype.kind == "f"):
        raise DtypeError(f"{name} must be integers, got dtype {arr.dtype}")
    if arr.dtype.kind == "u" and n and arr.max() > np.iinfo(np.int64).max:
        raise DtypeError(f"{name} must fit in int64, got {arr.max()}")
    arr = arr.astype(np.int64)
    uniq, counts = np.unique(arr, return_counts=True)
    if (counts > 1).any():
        dup = uniq[counts > 1]
        raise DuplicateIdError(f"{name} must be unique: {len(dup)} id(s) repeat, e.g. {dup[:5].tolist()}")
    return arr


def check_k(k: object, n: int, what: str = "len(memory)") -> int:
    """``k`` as an int in ``1..n`` (:class:`InvalidKError` otherwise, naming the value)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise InvalidKError(f"k must be an integer, got {k!r}")
    if not 1 <= int(k) <= n:
        raise InvalidKError(f"k={k} is outside 1..{what} = 1..{n}")
    return int(k)


def as_query_batch(
    x: object, dim: int, *, latent_shape: tuple[int, int] | None = None, name: str = "query"
) -> np.ndarray:
    """A query batch ``(B, dim)`` (float32 or float64 as given): one row ``(dim,)`` or one latent
    ``latent_shape`` becomes a batch of one, ``(B, T, D)`` is flattened; refused by name when
    not real numbers, empty, of another dimension, or not finite. The one check every search
    entry point shares (memories, sharded memories, ``trajmem.knn``)."""
    arr = as_float_array(x, name, None)
    if arr.ndim == 1:
        arr = arr[None]
    elif latent_shape is not None and arr.shape == tuple(latent_shape) and arr.shape[1] != dim:
        arr = arr[None]
    if arr.ndim == 3 and latent_shape is not None and arr.shape[1:] == tuple(latent_shape):
        arr = arr.reshape(len(arr), dim)
    want = (
        f"(N, {dim})" if latent_shape is None else f"(N, {latent_shape[0]}, {latent_shape[1]}) or (N, {dim})"
    )
    if arr.ndim != 2:
        raise ShapeError(f"{name} must have shape {want}, got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise EmptyInputError(f"the {name} batch is empty (shape {arr.shape})")
    if arr.shape[1] != dim:
        raise ShapeError(f"{name} must have shape {want}, got shape {arr.shape} (keys have dimension {dim})")
    check_finite(arr, name)
    return np.ascontiguousarray(arr)


#: elements checked at once by :func:`check_finite` (its boolean mask stays this small)
FINITE_CHUNK_ELEMENTS = 1 << 22


def check_finite(arr: np.ndarray, name: str, offset: int = 0) -> None:
    """Raise :class:`NonFiniteError` naming the first bad element of ``arr``.

    Checked in row chunks of at most :data:`FINITE_CHUNK_ELEMENTS` elements, so a memory-mapped
    key matrix is never shadowed by a mask of its size. ``offset`` is added to the first index
    (for arrays the caller itself checks in row chunks).
    """
    size = getattr(arr, "size", None)
    if size is not None and size <= FINITE_CHUNK_ELEMENTS and isinstance(arr, np.ndarray):
        if np.isfinite(arr).all():  # the common case of a small array in one step
            return
        parts: list[tuple[int, np.ndarray]] = [(0, arr)]
    elif np.ndim(arr) == 0 or len(arr) == 0:
        parts = [(0, np.asarray(arr))]
    else:
        row = max(1, int(np.prod(np.shape(arr)[1:], dtype=np.int64)))
        step = max(1, FINITE_CHUNK_ELEMENTS // row)
        parts = [(s, arr[s : s + step]) for s in range(0, len(arr), step)]
    for start, part in parts:
        finite = np.isfinite(part)
        if not finite.all():
            bad = np.argwhere(~finite)
            first = tuple(int(i) for i in bad[0])
            where = (first[0] + start + offset, *first[1:]) if first else ()
            raise NonFiniteError(
                f"{name} holds NaN or infinite value(s); the first is {part[first].item()!r} at index {where}"
            )


def check_nonempty(arr: np.ndarray, name: str) -> None:
    if arr.shape[0] == 0:
        raise EmptyInputError(f"{name} is empty (shape {arr.shape}); at least one row is needed")


def check_ndim(arr: np.ndarray, ndims: tuple[int, ...], name: str, expected: str) -> None:
    if arr.ndim not in ndims:
        raise ShapeError(f"{name} must have shape {expected}, got shape {arr.shape}")


def readonly(a: np.ndarray) -> np.ndarray:
    """``a`` itself, flagged read-only (a memory's arrays are snapshots)."""
    a.setflags(write=False)
    return a


def as_metadata(metadata: Mapping[str, Any] | None, n: int) -> dict[str, np.ndarray]:
    """Metadata columns as read-only ``(n,)`` arrays of numbers, booleans or str (names other
    than ``id``/``ids``, which ``exclude=`` reserves for memory ids)."""
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise MetadataError(
            f"metadata must be a mapping of column name to (N,) array, got {type(metadata).__name__}"
        )
    out: dict[str, np.ndarray] = {}
    for name, col in metadata.items():
        if not isinstance(name, str) or not name or name in ("id", "ids"):
            raise MetadataError(
                f"metadata column names must be non-empty strings other than 'id'/'ids', got {name!r}"
            )
        try:
            arr = np.asarray(col)
        except Exception as exc:  # ragged lists and the like
            raise MetadataError(f"metadata column {name!r} is not one value per row ({exc})") from None
        if arr.dtype == object:
            odd = [v for v in arr.reshape(-1) if not isinstance(v, (str, bytes, np.str_, np.bytes_))]
            if odd:  # str(None) would be stored as the string "None"
                raise MetadataError(
                    f"metadata column {name!r} holds objects that are not strings, e.g. {odd[0]!r}"
                )
            arr = arr.astype(str)
        if arr.dtype.kind == "S":
            arr = arr.astype(str)
        if arr.dtype.kind not in "biufU":
            raise MetadataError(
                f"metadata column {name!r} must be numbers, booleans or strings, got dtype {arr.dtype}"
            )
        if arr.shape != (n,):
            raise ShapeError(f"metadata column {name!r} must have shape ({n},), got shape {arr.shape}")
        if arr.dtype.kind == "f":
            check_finite(arr, f"metadata column {name!r}")
        out[name] = readonly(np.ascontiguousarray(arr))
    return out


def as_counts(counts: object, n: int) -> np.ndarray | None:
    """Duplicate counts as read-only ``(n,)`` int64, each at least 1 (``None`` stays ``None``)."""
    if counts is None:
        return None
    arr = np.asarray(counts)
    if arr.shape != (n,) or arr.dtype.kind not in "iu":
        raise ShapeError(f"counts must be ({n},) integers, got shape {arr.shape} dtype {arr.dtype}")
    if n and arr.min() < 1:
        raise ConfigError(f"counts must be at least 1, got {int(arr.min())}")
    return readonly(arr.astype(np.int64))
