"""Input checks shared by every public entry point (private)."""

from __future__ import annotations

import numpy as np

from .errors import DtypeError, EmptyInputError, NonFiniteError, ShapeError


def as_float_array(x: object, name: str, dtype: type | None = np.float32) -> np.ndarray:
    """Convert ``x`` to a C-contiguous floating array, refusing non-numeric input.

    ``dtype=None`` keeps float32/float64 input as it is and widens anything else to float64.
    """
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise DtypeError(f"{name} cannot be read as a numeric array: {exc}") from None
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise DtypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if dtype is None:
        dtype = arr.dtype if arr.dtype in (np.float32, np.float64) else np.float64
    return np.ascontiguousarray(arr, dtype=dtype)


def check_finite(arr: np.ndarray, name: str, offset: int = 0) -> None:
    """Raise :class:`NonFiniteError` naming the first bad element of ``arr``.

    ``offset`` is added to the first index (for arrays checked in row chunks).
    """
    finite = np.isfinite(arr)
    if not finite.all():
        bad = np.argwhere(~finite)
        first = tuple(int(i) for i in bad[0])
        where = (first[0] + offset, *first[1:])
        raise NonFiniteError(
            f"{name} holds NaN or infinite value(s); the first is {arr[first].item()!r} at index {where}"
        )


def check_nonempty(arr: np.ndarray, name: str) -> None:
    if arr.shape[0] == 0:
        raise EmptyInputError(f"{name} is empty (shape {arr.shape}); at least one row is needed")


def check_ndim(arr: np.ndarray, ndims: tuple[int, ...], name: str, expected: str) -> None:
    if arr.ndim not in ndims:
        raise ShapeError(f"{name} must have shape {expected}, got shape {arr.shape}")
