"""Retrieval keys: latents ``(N, T, D)`` flattened to ``T·D`` and normalised (docs/conventions.md).

``"flat"``: the flattened latent divided by its L2 norm (the paper's). ``"per_token"``: each
token divided by its norm and the whole scaled by ``1/√T``, so no token dominates. Both give
unit-norm keys whose inner product is the cosine similarity.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from ._validate import as_float_array, check_finite
from .errors import ConfigError, ShapeError, ZeroNormError

Normalization = Literal["flat", "per_token"]
NORMALIZATIONS: tuple[str, ...] = get_args(Normalization)


def check_normalization(value: object) -> str:
    if value not in NORMALIZATIONS:
        raise ConfigError(f"normalization must be one of {NORMALIZATIONS}, got {value!r}")
    return str(value)


def normalize(
    latents: object,
    normalization: str,
    latent_shape: tuple[int, int],
    *,
    name: str = "latents",
    row_offset: int = 0,
) -> np.ndarray:
    """Keys ``(N, T·D)`` float32 of unit norm from latents ``(N, T, D)`` or ``(N, T·D)``.

    Rows are normalised in float64 and rounded once to float32, so a key is a fixed function
    of the latent and its canonical float64 score is that of two float32 vectors. Normalising
    is idempotent: float32 rows that already are unit keys (norm, or per-token norm times √T,
    within 2⁻²³ of 1: what rounding a unit vector to float32 leaves) are kept bit for bit, so
    keys saved and loaded again, or passed back as queries, never move.

    Norms are computed in float64. Raises :class:`ZeroNormError` for a zero-norm row (or, with
    ``"per_token"``, a zero-norm token), naming the row (plus ``row_offset``: where a chunk of a
    larger matrix starts).

    No copy where none is needed: read-only float32 input (``np.load(..., mmap_mode="r")``, a
    read-only ``np.memmap``) whose rows are all unit keys comes back as itself (a 2-D view), so
    keys on disk stay on disk; only the checks run over it, in bounded chunks. A writeable array
    is copied (the memory must not change when the caller's array does).
    """
    check_normalization(normalization)
    t, d = latent_shape
    arr = as_float_array(latents, name, None)
    if arr.ndim == 3:
        if arr.shape[1:] != (t, d):
            raise ShapeError(f"{name} must have shape (N, {t}, {d}), got {arr.shape}")
    elif arr.ndim != 2 or arr.shape[1] != t * d:
        raise ShapeError(f"{name} must have shape (N, {t}, {d}) or (N, {t * d}), got {arr.shape}")
    n = len(arr)
    given = arr
    flat2d = arr.reshape(n, t * d)
    arr = arr.reshape(n, t, d)
    alias = arr.dtype == np.float32 and not arr.flags.writeable and np.shares_memory(flat2d, given)
    out: np.ndarray | None = None if alias else np.empty((n, t * d), dtype=np.float32)
    step = max(1, _CHUNK_ELEMENTS // max(t * d, 1))
    for start in range(0, n, step):  # float64 work in bounded chunks
        check_finite(given[start : start + step], name, offset=row_offset + start)  # index as given
        part = arr[start : start + step].astype(np.float64)
        # squares would overflow or underflow: bring to unit scale first — the whole row for
        # "flat", each token for "per_token" (its tokens are normalised one by one)
        rescaled = None
        if arr.dtype != np.float32:  # squares of float32 values never leave float64's range
            axes = (1, 2) if normalization == "flat" else 2
            peak = np.maximum(part.max(axis=axes), -part.min(axis=axes))  # |x| max, no temporary copy
            extreme = (peak > 1e150) | ((peak < 1e-150) & (peak > 0))
            if extreme.any():
                part[extreme] /= (
                    peak[extreme][:, None, None] if normalization == "flat" else peak[extreme][:, None]
                )
            rescaled = extreme if normalization == "flat" else extreme.any(axis=1)
        if normalization == "flat":
            norms = np.sqrt(np.einsum("ntd,ntd->n", part, part))
            _reject_zero(norms, name, row_offset + start)
            unit = np.abs(norms - 1.0) <= _UNIT_TOL
            part /= norms[:, None, None]
        else:
            norms = np.linalg.norm(part, axis=2)
            _reject_zero(norms, name, row_offset + start, per_token=True)
            unit = (np.abs(norms * np.sqrt(t) - 1.0) <= _UNIT_TOL).all(axis=1)
            part /= norms[:, :, None] * np.sqrt(t)
        if rescaled is not None:
            unit &= ~rescaled  # a rescaled row was not unit as given
        if out is None:
            if unit.all():
                continue  # still the input itself
            out = np.empty((n, t * d), dtype=np.float32)  # the first row that must change
            out[:start] = flat2d[:start]  # the unit rows before it, as they are
        block = out[start : start + step]
        block[:] = part.reshape(len(part), t * d)
        if arr.dtype == np.float32 and unit.any():
            block[unit] = arr[start : start + step][unit].reshape(-1, t * d)
    return flat2d if out is None else out


_CHUNK_ELEMENTS = 1 << 20  # 8 MB of float64 work per chunk, whatever N
_UNIT_TOL = 2.0**-23


def _reject_zero(norms: np.ndarray, name: str, offset: int, per_token: bool = False) -> None:
    zero = norms <= np.finfo(np.float64).tiny
    if zero.any():
        where = np.argwhere(zero)[0]
        row = int(where[0]) + offset
        what = f"row {row}, token {int(where[1])}" if per_token else f"row {row}"
        raise ZeroNormError(
            f"{name} has {int(zero.sum())} zero-norm {'token' if per_token else 'row'}(s), "
            f"the first at {what}: a zero vector has no direction and cannot be a key"
        )


def check_unit_keys(
    keys: np.ndarray,
    normalization: str,
    latent_shape: tuple[int, int],
    *,
    rows: np.ndarray | None = None,
    tol: float = 1e-3,
) -> str | None:
    """Why stored ``keys`` (or their ``rows``) are not keys of ``normalization`` — NaN or
    infinite values, a zero row, a norm (per-token norm × √T) away from 1 by more than ``tol`` —
    or None when they are. Checked in bounded chunks, float64 norms."""
    t, d = latent_shape
    idx = np.arange(len(keys)) if rows is None else np.asarray(rows)
    step = max(1, _CHUNK_ELEMENTS // max(t * d, 1))
    for s in range(0, len(idx), step):
        sel = idx[s : s + step]
        part = np.asarray(keys[sel] if rows is not None else keys[s : s + step], np.float64)
        bad = ~np.isfinite(part).all(axis=1)
        if bad.any():
            return f"key row {int(sel[np.argmax(bad)])} holds NaN or infinite values"
        part = part.reshape(len(part), t, d)
        if normalization == "flat":
            dev = np.abs(np.sqrt(np.einsum("ntd,ntd->n", part, part)) - 1.0)
        else:
            dev = np.abs(np.linalg.norm(part, axis=2) * np.sqrt(t) - 1.0).max(axis=1)
        if (dev > tol).any():
            j = int(np.argmax(dev > tol))
            return (
                f"key row {int(sel[j])} is not a unit key under {normalization!r} normalisation "
                f"(off by {float(dev[j]):.3g})"
            )
    return None
