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


def _check(keys: np.ndarray, rows: np.ndarray, k: int, i: int) -> None:
    """Refuse a shortlist (distinct, sorted) with rows outside the memory or fewer than ``k``."""
    if len(rows) and (rows[0] < 0 or rows[-1] >= len(keys)):
        bad = rows[0] if rows[0] < 0 else rows[-1]
        raise ConfigError(f"an index returned row {bad}, outside the memory's {len(keys)} rows")
    if len(rows) < k:
        raise ConfigError(f"an index returned {len(rows)} distinct rows for query {i}, fewer than k={k}")


def _top(rows: np.ndarray, scores64: np.ndarray, ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    s32 = scores64.astype(np.float32)
    order = np.lexsort((ids[rows], -s32))[:k]
    return rows[order], s32[order]


def _one(keys, rows, query, ids, k, likely=None):
    """Top-``k`` rows and canonical scores of one query from its distinct sorted ``rows``.

    Long shortlists are narrowed first: rows marked ``likely`` (a hint of the index) go
    straight to the float64 pass; the others get a float32 score and only those within
    :func:`shortlist_slack` of the K-th of all scores follow. A float32 score is within the
    error bound of the canonical one, so every row that can tie or beat the canonical K-th is
    kept whatever the hint was.
    """
    if not _long(len(rows), k):
        return _top(rows, rescore(keys, rows, query), ids, k)
    sure = np.zeros(len(rows), bool) if likely is None else likely
    rest = ~sure
    s32 = _gather_dot32(keys, rows[rest], query.astype(np.float32))
    s_sure = rescore(keys, rows[sure], query)
    mixed = np.concatenate([s_sure, s32.astype(np.float64)])
    kth = np.partition(mixed, len(mixed) - k)[len(mixed) - k]
    rest[rest] = s32 >= kth - shortlist_slack(keys.shape[1])
    rows = np.concatenate([rows[sure], rows[rest]])
    return _top(rows, np.concatenate([s_sure, rescore(keys, rows[len(s_sure) :], query)]), ids, k)


#: Shortlists at least this long are re-scored together with the other long ones of their batch
#: when their rows overlap: standstill queries all shortlist the same few thousand
#: near-standstill rows, so closely scored that most of them survive the float32 prefilter;
#: each row is then read and widened once for all of those queries instead of once per query.
SHARED_MIN_ROWS = 2048


def _shared_dots(
    keys: np.ndarray,
    rows: list[np.ndarray],
    queries: np.ndarray,
    n_threads: int,
    union: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Scores of each ``rows[j]`` against ``queries[j]`` in the queries' dtype (float32, or
    float64 from widened keys), reading every distinct row of the union once (``union``: the
    sorted distinct rows of ``rows``, where the caller has them)."""
    union = np.unique(np.concatenate(rows)) if union is None else union
    wide = queries.dtype == np.float64
    q = np.ascontiguousarray(queries)
    table = np.empty((len(q), len(union)), q.dtype)
    d = keys.shape[1]
    block = max(1, (1 << 20) // ((8 if wide else 4) * d))

    def work(span: range) -> None:
        buf = np.empty((block, d), keys.dtype)
        buf64 = np.empty((block, d), np.float64) if wide else buf
        for s in span:
            r = union[s : s + block]
            m = len(r)
            np.take(keys, r, axis=0, out=buf[:m], mode="clip")
            if wide:
                np.copyto(buf64[:m], buf[:m])
            # one matrix-vector product per query: OpenBLAS's gemm with a handful of columns
            # ran 2× slower per row here and did not scale across threads
            for j in range(len(q)):
                np.dot(buf64[:m], q[j], out=table[j, s : s + m])

    starts = np.arange(0, len(union), block)
    parts = [range(int(a[0]), int(a[-1]) + 1, block) for a in np.array_split(starts, n_threads) if len(a)]
    if len(parts) > 1:
        list(thread_pool().map(work, parts))
    elif parts:
        work(parts[0])
    return [table[j, np.searchsorted(union, r)] for j, r in enumerate(rows)]


def _shared_topk(
    keys: np.ndarray, rows: list[np.ndarray], queries64: np.ndarray, ids: np.ndarray, k: int, n_threads: int
) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """:func:`_one` for a group of long shortlists at once (hints unused: bf16 cannot order
    such rows), or ``None`` where the union of their rows is not at least half smaller."""
    union = np.unique(np.concatenate(rows))
    if 2 * len(union) > sum(len(r) for r in rows):
        return None
    s32 = _shared_dots(keys, rows, queries64.astype(np.float32), n_threads, union)
    slack = shortlist_slack(keys.shape[1])
    kept = []
    for r, s in zip(rows, s32):
        kth = np.partition(s, len(s) - k)[len(s) - k]
        kept.append(r[s >= kth - slack])
    s64 = _shared_dots(keys, kept, queries64, n_threads)
    return [_top(r, s, ids, k) for r, s in zip(kept, s64)]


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
    are processed on the shared pool when there are several, each worker taking the next
    query as it finishes one (shortlist lengths differ by 20× within a batch).
    """
    b = len(shortlists)
    if likely is None:
        likely = getattr(shortlists, "likely", None)
    out_rows = np.empty((b, k), dtype=np.int64)
    out_scores = np.empty((b, k), dtype=np.float32)
    n_threads = min(b, (os.cpu_count() or 1) if threads is None else max(1, threads))
    dist = [_distinct(shortlists[i], None if likely is None else likely[i]) for i in range(b)]
    for i, (r, _) in enumerate(dist):
        _check(keys, r, k, i)
    todo = list(range(b))
    dense = [i for i in todo if len(dist[i][0]) >= SHARED_MIN_ROWS]
    if len(dense) > 1:
        done = _shared_topk(keys, [dist[i][0] for i in dense], queries64[dense], ids, k, n_threads)
        for i, (r, s) in zip(dense if done is not None else [], done or []):
            out_rows[i], out_scores[i] = r, s
        todo = todo if done is None else sorted(set(todo) - set(dense))

    def work(i: int) -> None:
        out_rows[i], out_scores[i] = _one(keys, dist[i][0], queries64[i], ids, k, dist[i][1])

    if n_threads <= 1 or len(todo) <= 1:
        for i in todo:
            work(i)
    else:  # n_threads workers, each taking the next query from a shared queue
        queue = iter(todo)
        lock = Lock()

        def worker(_: int) -> None:
            while True:
                with lock:
                    i = next(queue, None)
                if i is None:
                    return
                work(i)

        list(thread_pool().map(worker, range(n_threads)))
    return out_rows, out_scores
