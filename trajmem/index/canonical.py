"""Canonical scores: the float64 re-score and the (−score, id) order of DESIGN.md.

Whatever found a shortlist (float32 BLAS, bf16, a projection, FAISS, shards), the final top-K
are re-scored in float64 from the stored float32 keys, rounded to float32 and sorted by
(−score, id). The products of two float32 numbers are exact in float64 and the float64 sum of
8,192 of them is accurate to ~1e-12, far below a float32 ulp, so the rounded score is a
function of the stored key and the query alone: results are bit-identical across thread
counts, chunk sizes, backends and shards. (Strictly: OpenBLAS sums one row in a slightly
different order depending on where it falls in a block of rows, ~1e-17 apart here, so a score
whose float64 sum lies that close to a float32 rounding midpoint, one in 10⁸ or fewer, could round
either way.)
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


def _one(keys, rows, query, ids, k, likely=None, n_threads=1):
    """Top-``k`` rows and canonical scores of one query from its distinct sorted ``rows``
    (a long shortlist's rows split across ``n_threads`` of the pool: only for a caller that is
    not a pool worker).

    Long shortlists are narrowed first: rows marked ``likely`` (a hint of the index) go
    straight to the float64 pass; the others get a float32 score and only those within
    :func:`shortlist_slack` of the K-th of all scores follow. A float32 score is within the
    error bound of the canonical one, so every row that can tie or beat the canonical K-th is
    kept whatever the hint was.
    """
    if not _long(len(rows), k):
        return _top(rows, rescore(keys, rows, query), ids, k)
    if len(rows) >= SHARED_MIN_ROWS:  # near-ties bf16 could not order: hints say nothing there
        return _centred_topk(keys, [rows], query[None], ids, k, n_threads)[0]
    sure = np.zeros(len(rows), bool) if likely is None else likely
    rest = ~sure
    s32 = _gather_dot32(keys, rows[rest], query.astype(np.float32))
    s_sure = rescore(keys, rows[sure], query)
    mixed = np.concatenate([s_sure, s32.astype(np.float64)])
    kth = np.partition(mixed, len(mixed) - k)[len(mixed) - k]
    rest[rest] = s32 >= kth - shortlist_slack(keys.shape[1])
    rows = np.concatenate([rows[sure], rows[rest]])
    return _top(rows, np.concatenate([s_sure, rescore(keys, rows[len(s_sure) :], query)]), ids, k)


#: Shortlists at least this long get the centred float32 prefilter of :func:`_centred_topk`,
#: together with the other long ones of their batch when their rows overlap: standstill queries
#: all shortlist the same few thousand near-standstill rows, so closely scored that most of
#: them would survive a plain float32 prefilter; each row is then read once for all of them.
SHARED_MIN_ROWS = 2048


def _row_sumsq(x: np.ndarray, out: np.ndarray) -> None:
    """``out[i] = Σⱼ x[i, j]²`` in x's dtype (np.vecdot where numpy has it: 1.5× einsum here)."""
    if hasattr(np, "vecdot"):
        np.vecdot(x, x, out=out)
    else:  # numpy < 2
        np.einsum("ij,ij->i", x, x, out=out)


def _shared_dots(
    keys: np.ndarray,
    union: np.ndarray,
    queries: np.ndarray,
    n_threads: int,
    centre: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Scores ``(len(queries), len(union))`` of the sorted distinct rows ``union`` against every
    query, each row read once: float64 from widened keys (the canonical score) when the queries
    are float64; float32 when they are float32, then of ``keys[r] − centre`` with the float32
    norms ``(len(union),)`` of those differences as second output (``None`` otherwise)."""
    wide = queries.dtype == np.float64
    q = np.ascontiguousarray(queries)
    table = np.empty((len(q), len(union)), q.dtype)
    norms2 = np.empty(len(union), np.float32) if centre is not None else None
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
            elif centre is not None:
                np.subtract(buf[:m], centre, out=buf[:m])
                _row_sumsq(buf[:m], norms2[s : s + m])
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
    return table, None if norms2 is None else np.sqrt(norms2)


def _centred_bounds(norms: np.ndarray, qnorm: float, cnorm: float, dim: int) -> np.ndarray:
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


def _centred_topk(
    keys: np.ndarray,
    rows: list[np.ndarray],
    queries64: np.ndarray,
    ids: np.ndarray,
    k: int,
    n_threads: int,
    union: np.ndarray | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`_one` for long shortlists (hints unused: bf16 cannot order such rows), several
    at once where their rows overlap: each distinct row of ``union`` (the sorted distinct rows
    of ``rows``, where the caller has them) is read once for all of them.

    Such shortlists are long because their rows are near-copies of one another (standstill
    keys): scores closer together than a float32 error bound of a unit key. The float32 pass
    scores ``k − c`` instead, ``c`` a centre of the rows, so each row's error bound shrinks with
    ``‖k − c‖`` (~10⁻³ for standstill keys) and only rows that can still reach the K-th go on to
    the float64 pass."""
    union = np.unique(np.concatenate(rows)) if union is None else union
    d = keys.shape[1]
    sample = union[np.linspace(0, len(union) - 1, min(256, len(union))).astype(np.int64)]
    centre = np.asarray(keys[sample], np.float64).mean(0).astype(keys.dtype)
    c64 = centre.astype(np.float64)
    c_norm = float(np.linalg.norm(c64))
    s32, norms = _shared_dots(keys, union, queries64.astype(np.float32), n_threads, centre)
    kept = []
    for j, r in enumerate(rows):
        at = np.searchsorted(union, r)
        q = queries64[j]
        q_off = float(np.linalg.norm(q.astype(np.float32) - q))  # 0 for float32 queries
        est = s32[j, at].astype(np.float64) + float(c64 @ q)
        err = _centred_bounds(norms[at], float(np.linalg.norm(q)), c_norm, d)
        err += norms[at].astype(np.float64) * (1 + 1e-3) * q_off
        low = est - err
        kth = np.partition(low, len(low) - k)[len(low) - k]
        # a row ties or beats the canonical K-th only if its score can reach within a float32
        # ulp of 1.0 below the K-th lower bound
        kept.append(r[est + err >= kth - 2.0**-23])
    union_kept = np.unique(np.concatenate(kept))
    s64, _ = _shared_dots(keys, union_kept, queries64, n_threads)
    return [_top(r, s64[j, np.searchsorted(union_kept, r)], ids, k) for j, r in enumerate(kept)]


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
    pool_threads = (os.cpu_count() or 1) if threads is None else max(1, threads)
    n_threads = min(b, pool_threads)
    dist = [_distinct(shortlists[i], None if likely is None else likely[i]) for i in range(b)]
    for i, (r, _) in enumerate(dist):
        _check(keys, r, k, i)
    todo = list(range(b))
    dense = [i for i in todo if len(dist[i][0]) >= SHARED_MIN_ROWS]
    if len(dense) > 1:  # read together where that reads each row at most half as often
        rows = [dist[i][0] for i in dense]
        union = np.unique(np.concatenate(rows))
        if 2 * len(union) <= sum(len(r) for r in rows):
            done = _centred_topk(keys, rows, queries64[dense], ids, k, n_threads, union)
            for i, (r, s) in zip(dense, done):
                out_rows[i], out_scores[i] = r, s
            todo = sorted(set(todo) - set(dense))

    if len(todo) == 1:  # a lone query: a long shortlist's rows across the pool
        i = todo[0]
        out_rows[i], out_scores[i] = _one(keys, dist[i][0], queries64[i], ids, k, dist[i][1], pool_threads)
        todo = []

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
