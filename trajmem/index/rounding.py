"""The rounding proof behind canonical scores (docs/conventions.md, "Canonical scores").

Error bounds of float32 and float64 inner products of unit keys, the shortlist slack they
imply, and :func:`correctly_rounded`: the float32 rounding of the *exact* inner product from a
float64 sum in any order, so that a score depends on the key and the query alone.
"""

from __future__ import annotations

import math

import numpy as np

from . import kernels

#: λ of the probabilistic bound below: a failure probability of 2·exp(−λ²/2) ≈ 4e-22 per score.
PROBABILISTIC_LAMBDA = 10.0


def float32_error_bound(dim: int) -> float:
    """Bound on |fl32(q·k) − q·k| for unit float32 vectors of ``dim`` components.

    The smaller of Higham's worst case γ_d = d·u/(1 − d·u) (any summation order) and the
    probabilistic bound λ·√d·u of Higham & Mary (2019), which holds with probability at least
    1 − 2·exp(−λ²/2) when rounding errors are independent and of mean zero (λ = 10 here), with
    u = 2⁻²⁴. For d = 8,192 the worst case would keep ~10× more rows for the float64 re-score
    on no evidence; the probabilistic bound is what makes exact search cheap at paper scale.
    """
    u = 2.0**-24
    worst = (dim * u) / (1 - dim * u)
    return min(worst, PROBABILISTIC_LAMBDA * np.sqrt(dim) * u)


def shortlist_slack(dim: int) -> float:
    """How far below the K-th float32 score a candidate must be kept to be safe.

    A row whose canonical score ties or beats the K-th can sit at most two error bounds and one
    float32 ulp of 1.0 below the K-th float32 score.
    """
    return 2 * float32_error_bound(dim) + 2.0**-23


#: Unit keys: every memory's rows have norm 1 within ~d·2⁻²⁴; the rounding guard allows 1.001.
KEY_NORM_BOUND = 1.001


def float64_error_bound(dim: int) -> float:
    """γ_d = d·u/(1 − d·u), u = 2⁻⁵³: bound on |fl64(Σ xᵢ) − Σ xᵢ| relative to Σ|xᵢ| for ``dim``
    exact products summed in float64 in any order (with or without FMA)."""
    u = 2.0**-53
    return dim * u / (1 - dim * u)


def correctly_rounded(
    keys: np.ndarray, rows: np.ndarray, query: np.ndarray, scores64: np.ndarray
) -> np.ndarray:
    """The float32 rounding (to nearest, ties to even) of the exact inner products of
    ``keys[rows]`` with ``query (d,)`` (float64 holding float32 values), from their float64
    sums ``scores64 (len(rows),)`` in any order of summation: ``(len(rows),)`` float32.

    A float64 sum is within :func:`float64_error_bound` · ‖k‖‖q‖ of the exact value (keys of norm
    at most :data:`KEY_NORM_BOUND`), so its own rounding is the exact one unless a float32
    rounding midpoint lies that close; those few (~3e-5 of unit-scale scores at d = 8,192) are
    summed exactly (``math.fsum`` of the products, which are exact in float64).
    """
    rows = np.asarray(rows)
    return correctly_rounded_each(keys, rows[None], np.asarray(query)[None], np.asarray(scores64)[None])[0]


def correctly_rounded_each(
    keys: np.ndarray, rows: np.ndarray, queries: np.ndarray, scores64: np.ndarray
) -> np.ndarray:
    """:func:`correctly_rounded` for a batch: each query ``queries[j] (d,)`` with its own rows
    ``rows[j]`` and float64 sums ``scores64[j]`` (``rows``, ``scores64``: ``(B, m)``); ``(B, m)``
    float32, every score the rounding of its exact inner product."""
    scores64 = np.asarray(scores64, np.float64)
    if scores64.size == 0:
        return scores64.astype(np.float32)
    qnorm = np.linalg.norm(np.asarray(queries, np.float64), axis=1)
    # the exact value lies within eps of its float64 sum; eps also covers the rounding of
    # s ± eps below (|s| <= |q| * KEY_NORM_BOUND), so where both ends round to one float32 every
    # value between them does too (a midpoint inside would split them), and otherwise the
    # exact sum decides
    bound = KEY_NORM_BOUND * qnorm
    eps = float64_error_bound(keys.shape[1]) * (1 + 1e-6) * bound + 2.0**-51 * bound
    fast = kernels.round_each(scores64, eps) if scores64.ndim == 2 else None
    if fast is not None:
        s32, flat = fast
        near = np.column_stack(np.unravel_index(flat, s32.shape)) if len(flat) else ()
    else:
        s32 = scores64.astype(np.float32)
        e = eps[:, None]
        near = np.argwhere((scores64 - e).astype(np.float32) != (scores64 + e).astype(np.float32))
    for j, i in near:
        s32[j, i] = _exact_float32(np.asarray(keys[rows[j, i]], np.float64) * queries[j])
    return s32


def _exact_float32(products: np.ndarray) -> np.float32:
    """The float32 rounding (to nearest, ties to even) of the exact sum of ``products`` (each
    exact in float64)."""
    f = math.fsum(products.tolist())  # the exact sum, rounded once to float64
    r = np.float32(f)
    if float(r) != f:
        other = np.nextafter(r, np.float32(np.inf if float(r) < f else -np.inf))
        lo, hi = min(r, other), max(r, other)
        if (float(lo) + float(hi)) * 0.5 == f:  # f is a midpoint: the side of the exact sum decides
            side = math.fsum([*products.tolist(), -f])
            r = hi if side > 0 else lo if side < 0 else r
    return r


def centred_error_bound(norms: np.ndarray, qnorm: float, cnorm: float, dim: int) -> np.ndarray:
    """Bound on |est − q·k| for est = fl32((k − c)·q) + (c·q in float64), per row, from the
    float32 norms of the differences ``D = fl32(k − c)``: the float32 dot (as
    :func:`float32_error_bound`, relative to Σ|Dⱼqⱼ| ≤ ‖D‖‖q‖), the subtraction's own rounding
    (u relative to each |kⱼ − cⱼ|), the float32 sum of squares behind ‖D‖ (any order, Higham's
    γ_d), and the float64 terms (d·2⁻⁵³ relative, and the final addition)."""
    u = 2.0**-24
    worst = dim * u / (1 - dim * u)
    d_norm = norms.astype(np.float64) / np.sqrt(1 - worst) * (1 + 4 * u)
    rel = (float32_error_bound(dim) + u / (1 - u)) * (1 + 1e-6)
    return rel * d_norm * qnorm + dim * 2.0**-52 * (cnorm * qnorm + 1.0)
