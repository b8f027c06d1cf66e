"""Canonical scores: the float64 re-score and the (−score, id) order of DESIGN.md.

Whatever found a shortlist (float32 BLAS, bf16, a projection, FAISS, shards), the final top-K
are re-scored in float64 from the stored float32 keys, rounded to float32 and sorted by
(−score, id). The products of two float32 numbers are exact in float64 and the float64 sum of
8,192 of them is accurate to ~1e-12, far below a float32 ulp, so the rounded score is a
function of the stored key and the query alone: results are bit-identical across thread
counts, chunk sizes, backends and shards.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from threading import Lock

import numpy as np

from ..errors import ConfigError

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = Lock()


def thread_pool() -> ThreadPoolExecutor:
    """The library's shared worker pool (one thread per core), created on first use."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="trajmem")
        return _POOL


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


def rescore(keys: np.ndarray, rows: np.ndarray, query: np.ndarray, block_bytes: int = 1 << 20) -> np.ndarray:
    """float64 scores ``(len(rows),)`` of ``keys[rows]`` against one float64 ``query (d,)``.

    Rows are gathered and widened in blocks of about ``block_bytes`` so that no float64 copy of
    more than a block ever exists. ``rows`` must be valid row numbers (they come from an index).
    """
    d = keys.shape[1]
    query = np.ascontiguousarray(query, dtype=np.float64)
    step = max(1, block_bytes // (8 * d))
    out = np.empty(len(rows), dtype=np.float64)
    buf32 = np.empty((min(step, len(rows)), d), dtype=keys.dtype)
    buf64 = np.empty((min(step, len(rows)), d), dtype=np.float64)
    for i in range(0, len(rows), step):
        r = rows[i : i + step]
        m = len(r)
        # mode="raise" with out= gathers into a hidden copy of out first (as costly as the
        # gather itself); the rows come from an index, so "clip" never changes one.
        np.take(keys, r, axis=0, out=buf32[:m], mode="clip")
        np.copyto(buf64[:m], buf32[:m])
        np.dot(buf64[:m], query, out=out[i : i + m])
    return out


def _gather_dot32(
    keys: np.ndarray, rows: np.ndarray, q32: np.ndarray, block_bytes: int = 1 << 20
) -> np.ndarray:
    d = keys.shape[1]
    step = max(1, block_bytes // (4 * d))
    out = np.empty(len(rows), np.float32)
    buf = np.empty((min(step, len(rows)), d), dtype=keys.dtype)
    for i in range(0, len(rows), step):
        r = rows[i : i + step]
        np.take(keys, r, axis=0, out=buf[: len(r)], mode="clip")
        np.dot(buf[: len(r)], q32, out=out[i : i + len(r)])
    return out


def _prefilter(
    keys: np.ndarray, rows: np.ndarray, query: np.ndarray, k: int, block_bytes: int = 1 << 20
) -> np.ndarray:
    """The rows of a long shortlist whose float32 score may still place them in the top ``k``.

    A float32 pass over the gathered rows (half the bytes of the float64 one, no widening)
    keeps every row within :func:`shortlist_slack` of the K-th float32 score, the same bound
    the exact flat index relies on, so the canonical top-K is unchanged.
    """
    d = keys.shape[1]
    s32 = _gather_dot32(keys, rows, query.astype(np.float32), block_bytes)
    kth = np.partition(s32, len(s32) - k)[len(s32) - k]
    return rows[s32 >= kth - np.float32(shortlist_slack(d))]


def _one(keys, rows, query, ids, k, i=0):
    rows = np.unique(np.asarray(rows, dtype=np.int64))  # sorted; a row listed twice counts once
    if len(rows) and (rows[0] < 0 or rows[-1] >= len(keys)):
        bad = rows[0] if rows[0] < 0 else rows[-1]
        raise ConfigError(f"an index returned row {bad}, outside the memory's {len(keys)} rows")
    if len(rows) < k:
        raise ConfigError(f"an index returned {len(rows)} distinct rows for query {i}, fewer than k={k}")
    if len(rows) > k + max(64, k // 4):
        rows = _prefilter(keys, rows, query, k)
    s32 = rescore(keys, rows, query).astype(np.float32)
    order = np.lexsort((ids[rows], -s32))[:k]
    return rows[order], s32[order]


def canonical_topk(
    keys: np.ndarray,
    shortlists: Sequence[np.ndarray],
    queries64: np.ndarray,
    ids: np.ndarray,
    k: int,
    *,
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` rows ``(B, k)`` int64 and canonical scores ``(B, k)`` float32 per shortlist.

    ``shortlists[b]`` are row numbers of ``keys`` that must contain the true top-``k`` of
    query ``b`` (and every row tying with the K-th); ``ids`` are the memory ids that break
    ties. Queries are processed on the shared pool when there are several.
    """
    b = len(shortlists)
    out_rows = np.empty((b, k), dtype=np.int64)
    out_scores = np.empty((b, k), dtype=np.float32)

    def work(i: int) -> None:
        out_rows[i], out_scores[i] = _one(keys, shortlists[i], queries64[i], ids, k, i)

    n_threads = min(b, (os.cpu_count() or 1) if threads is None else max(1, threads))
    if n_threads <= 1:
        for i in range(b):
            work(i)
    else:  # one task per worker, each a contiguous range of queries
        bounds = np.linspace(0, b, n_threads + 1).astype(int)
        ranges = [range(bounds[j], bounds[j + 1]) for j in range(n_threads)]
        list(thread_pool().map(lambda rg: [work(i) for i in rg], ranges))
    return out_rows, out_scores
