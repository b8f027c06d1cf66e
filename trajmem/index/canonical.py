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


def _distinct(rows: np.ndarray, likely: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Sorted distinct rows; a row is likely if any of its copies is."""
    rows = np.asarray(rows, dtype=np.int64)
    if likely is None:
        return np.unique(rows), None
    order = np.argsort(rows, kind="stable")
    r = rows[order]
    first = np.flatnonzero(np.r_[True, r[1:] != r[:-1]]) if len(r) else np.zeros(0, np.int64)
    lk = np.logical_or.reduceat(np.asarray(likely, bool)[order], first) if len(r) else np.zeros(0, bool)
    return r[first], lk


def _long(n: int, k: int) -> bool:
    """Whether a shortlist of ``n`` rows is long enough for the float32 prefilter to pay."""
    return n > k + max(64, k // 4)


def _one(keys, rows, query, ids, k, i=0, likely=None, s32=None):
    """Top-``k`` rows and canonical scores of one query from its distinct sorted ``rows``.

    Long shortlists are narrowed first: rows marked ``likely`` (a hint of the index) go
    straight to the float64 pass; the others get a float32 score (``s32`` where the caller
    computed it already) and only those within :func:`shortlist_slack` of the K-th of all
    scores follow. A float32 score is within the error bound of the canonical one, so every
    row that can tie or beat the canonical K-th is kept whatever the hint was.
    """
    if len(rows) and (rows[0] < 0 or rows[-1] >= len(keys)):
        bad = rows[0] if rows[0] < 0 else rows[-1]
        raise ConfigError(f"an index returned row {bad}, outside the memory's {len(keys)} rows")
    if len(rows) < k:
        raise ConfigError(f"an index returned {len(rows)} distinct rows for query {i}, fewer than k={k}")
    if not _long(len(rows), k):
        scores = rescore(keys, rows, query)
    else:
        sure = np.zeros(len(rows), bool) if likely is None else likely
        rest = ~sure
        if s32 is None:
            s32 = np.zeros(len(rows), np.float32)
            s32[rest] = _gather_dot32(keys, rows[rest], query.astype(np.float32))
        s_sure = rescore(keys, rows[sure], query)
        mixed = np.concatenate([s_sure, s32[rest].astype(np.float64)])
        kth = np.partition(mixed, len(mixed) - k)[len(mixed) - k]
        rest[rest] = s32[rest] >= kth - shortlist_slack(keys.shape[1])
        rows = np.concatenate([rows[sure], rows[rest]])
        scores = np.concatenate([s_sure, rescore(keys, rows[len(s_sure) :], query)])
    s32 = scores.astype(np.float32)
    order = np.lexsort((ids[rows], -s32))[:k]
    return rows[order], s32[order]


#: A shortlist this long goes through a float32 prefilter shared with the other long ones of
#: its batch when their rows overlap (standstill queries all shortlist the same near-standstill
#: rows, thousands each): each row is then read once for all of them.
SHARED_MIN_ROWS = 2048


def _shared_scores(
    keys: np.ndarray, rows: list[np.ndarray], queries: np.ndarray, n_threads: int, block: int = 32
) -> list[np.ndarray] | None:
    """float32 scores of each ``rows[j]`` against ``queries[j]``, reading every distinct row of
    the union once (``None`` when the union is not at least twice smaller than the sum)."""
    union = np.unique(np.concatenate(rows))
    if 2 * len(union) > sum(len(r) for r in rows):
        return None
    q32 = np.ascontiguousarray(queries, dtype=np.float32)
    table = np.empty((len(union), len(q32)), np.float32)

    def work(span: range) -> None:
        buf = np.empty((block, keys.shape[1]), keys.dtype)
        for s in span:
            r = union[s : s + block]
            np.take(keys, r, axis=0, out=buf[: len(r)], mode="clip")
            np.matmul(buf[: len(r)], q32.T, out=table[s : s + len(r)])

    starts = np.arange(0, len(union), block)
    parts = [range(int(a[0]), int(a[-1]) + 1, block) for a in np.array_split(starts, n_threads) if len(a)]
    if len(parts) > 1:
        list(thread_pool().map(work, parts))
    else:
        work(parts[0])
    return [table[np.searchsorted(union, r), j] for j, r in enumerate(rows)]


def canonical_topk(
    keys: np.ndarray,
    shortlists: Sequence[np.ndarray],
    queries64: np.ndarray,
    ids: np.ndarray,
    k: int,
    *,
    threads: int | None = None,
    likely: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` rows ``(B, k)`` int64 and canonical scores ``(B, k)`` float32 per shortlist.

    ``shortlists[b]`` are row numbers of ``keys`` that must contain the true top-``k`` of
    query ``b`` (and every row tying with the K-th); ``ids`` are the memory ids that break
    ties. ``likely[b]`` (optional, bool, aligned with ``shortlists[b]``) marks the rows the
    index expects in the top-``k``: a hint for speed that never changes the result. Queries
    are processed on the shared pool when there are several.
    """
    b = len(shortlists)
    if likely is None:
        likely = getattr(shortlists, "likely", None)
    out_rows = np.empty((b, k), dtype=np.int64)
    out_scores = np.empty((b, k), dtype=np.float32)
    n_threads = min(b, (os.cpu_count() or 1) if threads is None else max(1, threads))
    dist = [_distinct(shortlists[i], None if likely is None else likely[i]) for i in range(b)]
    pre: dict[int, np.ndarray] = {}
    dense = [i for i, (r, lk) in enumerate(dist) if len(r) >= SHARED_MIN_ROWS]
    if len(dense) > 1:
        rest = [(r if lk is None else r[~lk]) for r, lk in (dist[i] for i in dense)]
        shared = _shared_scores(keys, rest, queries64[dense], max(1, n_threads))
        for j, i in enumerate(dense if shared is not None else []):
            r, lk = dist[i]
            s = np.zeros(len(r), np.float32)
            s[slice(None) if lk is None else ~lk] = shared[j]
            pre[i] = s

    def work(i: int) -> None:
        r, lk = dist[i]
        out_rows[i], out_scores[i] = _one(keys, r, queries64[i], ids, k, i, lk, pre.get(i))

    if n_threads <= 1:
        for i in range(b):
            work(i)
    else:  # one task per worker, each a contiguous range of queries
        bounds = np.linspace(0, b, n_threads + 1).astype(int)
        ranges = [range(bounds[j], bounds[j + 1]) for j in range(n_threads)]
        list(thread_pool().map(lambda rg: [work(i) for i in rg], ranges))
    return out_rows, out_scores
