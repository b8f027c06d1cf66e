"""Canonical scores: the float64 re-score and the (−score, id) order of docs/conventions.md.

Whatever found a shortlist (float32 BLAS, bf16, a projection, FAISS, shards), the final top-K
are re-scored in float64 from the stored float32 keys, rounded to float32 and sorted by
(−score, id). The products of two float32 numbers are exact in float64, and the float64 sum of
8,192 of them is within γ_d = d·2⁻⁵³ ≈ 9e-13 of the exact inner product whatever the order of
summation. The rounding to float32 is the rounding of the *exact* inner product
(:func:`correctly_rounded`): a float64 sum that lies within that bound of a float32 rounding
midpoint (about 3 in 10⁵ of unit-scale scores) is settled by an exact sum of its products. So a
score is a function of the stored key and the query alone, and results are bit-identical across
thread counts, chunk sizes, summation orders (matrix-vector or matrix-matrix products, CPU or
GPU), backends and shards.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from contextlib import nullcontext
from threading import current_thread

import numpy as np

from ..errors import ConfigError
from ..storage.random_access import mapped, prefetch
from . import kernels
from .pool import POOL_PREFIX, each, one_blas_thread, thread_pool
from .rounding import centred_error_bound, correctly_rounded, correctly_rounded_each, shortlist_slack

_CPUS = os.cpu_count() or 1  # read once: os.cpu_count() costs a syscall per search

__all__ = ["canonical_topk", "rescore"]


def rescore(keys: np.ndarray, rows: np.ndarray, query: np.ndarray, block_bytes: int = 1 << 20) -> np.ndarray:
    """float64 scores ``(len(rows),)`` of ``keys[rows]`` against one float64 ``query (d,)``.

    The compiled kernel (:mod:`~trajmem.index.kernels`) where it was built; else the rows are
    gathered and widened in blocks of about ``block_bytes`` so that no float64 copy of more than
    a block ever exists. ``rows`` must be valid row numbers (they come from an index).
    """
    step = max(1, block_bytes // (8 * keys.shape[1]))
    return _dots64(keys, rows, np.ascontiguousarray(query, np.float64)[None], block_rows=step)[:, 0]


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


def _dots64(
    keys: np.ndarray,
    rows: np.ndarray,
    queries64: np.ndarray,
    n_threads: int = 1,
    block_rows: int | None = None,
) -> np.ndarray:
    """float64 scores ``(len(rows), nq)`` of ``keys[rows]`` against ``queries64 (nq, d)``: the
    compiled kernel, else numpy (blocks of ``block_rows`` rows, :data:`GROUP_BLOCK_ROWS` unless
    given, gathered, widened and multiplied by all the queries at once); the rows split across
    ``n_threads`` of the pool (only for a caller that is not a pool worker) when there are
    enough of them. :func:`rescore` is its one-query form."""
    parts = [rows] if n_threads <= 1 or len(rows) < 128 else np.array_split(rows, n_threads)
    if len(parts) > 1:
        with one_blas_thread() if not kernels.available() else nullcontext():
            done = thread_pool().map(lambda r: _dots64(keys, r, queries64, 1, block_rows), parts)
            return np.concatenate(list(done))
    fast = kernels.gather_dot64(keys, rows, queries64)
    if fast is not None:
        return fast
    d = keys.shape[1]
    block_rows = block_rows or GROUP_BLOCK_ROWS
    q_t = np.ascontiguousarray(queries64, np.float64).T
    out = np.empty((len(rows), q_t.shape[1]), np.float64)
    b32 = np.empty((min(block_rows, len(rows)), d), keys.dtype)
    b64 = np.empty((len(b32), d), np.float64)
    for s in range(0, len(rows), block_rows):
        r = rows[s : s + block_rows]
        m = len(r)
        # mode="raise" with out= gathers into a hidden copy of out first (as costly as the
        # gather itself); the rows come from an index, so "clip" never changes one.
        np.take(keys, r, axis=0, out=b32[:m], mode="clip")
        np.copyto(b64[:m], b32[:m])
        np.dot(b64[:m], q_t, out=out[s : s + m])
    return out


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


def _top(
    keys: np.ndarray, rows: np.ndarray, scores64: np.ndarray, query: np.ndarray, ids: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    s32 = correctly_rounded(keys, rows, query, scores64)
    order = np.lexsort((ids[rows], -s32))[:k]
    return rows[order], s32[order]


def _one(keys, rows, query, ids, k, likely=None, n_threads=1):
    """Top-``k`` rows and canonical scores of one query from its distinct sorted ``rows``
    (a long shortlist's rows split across ``n_threads`` of the pool: only for a caller that is
    not a pool worker).

    Without the compiled kernel, long shortlists are narrowed first: rows marked ``likely`` (a
    hint of the index) go straight to the float64 pass; the others get a float32 score and only those within
    :func:`shortlist_slack` of the K-th of all scores follow. A float32 score is within the
    error bound of the canonical one, so every row that can tie or beat the canonical K-th is
    kept whatever the hint was.
    """
    if not _long(len(rows), k):
        return _top(keys, rows, rescore(keys, rows, query), query, ids, k)
    if len(rows) >= SHARED_MIN_ROWS:  # near-ties bf16 could not order: hints say nothing there
        return _centred_topk(keys, [rows], query[None], ids, k, n_threads)[0]
    if kernels.available():  # a float64 score costs what numpy's float32 one would: no prefilter
        return _top(keys, rows, _dots64(keys, rows, query[None], n_threads)[:, 0], query, ids, k)
    sure = np.zeros(len(rows), bool) if likely is None else likely
    rest = ~sure
    s32 = _gather_dot32(keys, rows[rest], query.astype(np.float32))
    s_sure = rescore(keys, rows[sure], query)
    mixed = np.concatenate([s_sure, s32.astype(np.float64)])
    kth = np.partition(mixed, len(mixed) - k)[len(mixed) - k]
    rest[rest] = s32 >= kth - shortlist_slack(keys.shape[1])
    rows = np.concatenate([rows[sure], rows[rest]])
    s64 = np.concatenate([s_sure, rescore(keys, rows[len(s_sure) :], query)])
    return _top(keys, rows, s64, query, ids, k)


#: Shortlists at least this long get the centred float32 prefilter of :func:`_centred_topk`,
#: together with the other long ones of their batch when their rows overlap: standstill queries
#: all shortlist the same few thousand near-standstill rows, so closely scored that most of
#: them would survive a plain float32 prefilter; each row is then read once for all of them.
SHARED_MIN_ROWS = 2048


def _row_sumsq(x: np.ndarray, out: np.ndarray) -> None:
    """``out[i] = Σⱼ x[i, j]²`` in x's dtype (np.vecdot where numpy has it, faster than einsum)."""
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
    query, each row read once for all of them: float64 (:func:`_dots64`; the canonical score
    before :func:`correctly_rounded`) when the queries are float64; float32 when they are
    float32, then of ``keys[r] − centre`` where a ``centre`` is given, with the float32 norms
    ``(len(union),)`` of those differences as second output (``None`` otherwise)."""
    if queries.dtype == np.float64:
        return _dots64(keys, union, queries, n_threads).T, None
    q_t = np.ascontiguousarray(queries).T
    table = np.empty((len(union), len(queries)), queries.dtype)
    norms2 = np.empty(len(union), np.float32) if centre is not None else None
    d = keys.shape[1]
    block = GROUP_BLOCK_ROWS

    def work(span: range) -> None:
        buf = np.empty((block, d), keys.dtype)
        for s in span:
            r = union[s : s + block]
            m = len(r)
            np.take(keys, r, axis=0, out=buf[:m], mode="clip")
            if centre is not None:
                np.subtract(buf[:m], centre, out=buf[:m])
                _row_sumsq(buf[:m], norms2[s : s + m])  # type: ignore[index]  # set with centre
            np.dot(buf[:m], q_t, out=table[s : s + m])

    starts = np.arange(0, len(union), block)
    parts = [range(int(a[0]), int(a[-1]) + 1, block) for a in np.array_split(starts, n_threads) if len(a)]
    with one_blas_thread():
        if len(parts) > 1:
            list(thread_pool().map(work, parts))
        elif parts:
            work(parts[0])
    return table.T, None if norms2 is None else np.sqrt(norms2)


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
    the float64 pass. With the compiled kernel every row of the union goes to float64 at once
    (faster than the float32 pass there: docs/design/rescore.md)."""
    union = np.unique(np.concatenate(rows)) if union is None else union
    if kernels.available():  # float64 scores of every row cost what the float32 pass would
        s64 = _dots64(keys, union, queries64, n_threads).T
        return [
            _top(keys, r, s64[j, np.searchsorted(union, r)], queries64[j], ids, k) for j, r in enumerate(rows)
        ]
    d = keys.shape[1]
    sample = union[np.linspace(0, len(union) - 1, min(256, len(union))).astype(np.int64)]
    centre = np.asarray(keys[sample], np.float64).mean(0).astype(keys.dtype)
    c64 = centre.astype(np.float64)
    c_norm = float(np.linalg.norm(c64))
    s32, norms_or_none = _shared_dots(keys, union, queries64.astype(np.float32), n_threads, centre)
    assert norms_or_none is not None  # a centre was given
    norms = norms_or_none
    kept = []
    for j, r in enumerate(rows):
        at = np.searchsorted(union, r)
        q = queries64[j]
        q_off = float(np.linalg.norm(q.astype(np.float32) - q))  # 0 for float32 queries
        est = s32[j, at].astype(np.float64) + float(c64 @ q)
        err = centred_error_bound(norms[at], float(np.linalg.norm(q)), c_norm, d)
        err += norms[at].astype(np.float64) * (1 + 1e-3) * q_off
        low = est - err
        kth = np.partition(low, len(low) - k)[len(low) - k]
        # a row ties or beats the canonical K-th only if its score can reach within a float32
        # ulp of 1.0 below the K-th lower bound
        kept.append(r[est + err >= kth - 2.0**-23])
    union_kept = np.unique(np.concatenate(kept))
    s64, _ = _shared_dots(keys, union_kept, queries64, n_threads)
    return [
        _top(keys, r, s64[j, np.searchsorted(union_kept, r)], queries64[j], ids, k)
        for j, r in enumerate(kept)
    ]


#: Ordinary shortlists of a batch are re-scored in groups of this many similar queries (the
#: rows of a group read once for all of them), in blocks of this many rows, once a batch has
#: at least GROUP_MIN_QUERIES of them.
GROUP_QUERIES = 4


GROUP_BLOCK_ROWS = 16


GROUP_MIN_QUERIES = 8


#: A group whose distinct rows are more than this share of the rows its queries read one by one
#: is re-scored query by query: its product would multiply every query by rows it never
#: shortlisted (IVF shortlists of unlike queries share 0-8 % of their rows: 1.5x slower grouped;
#: at 0.73-0.75 both ways were within 10 %, at 0.25-0.29 grouped was 5-25 % faster; AVX2,
#: 200k x 1,024, batch 64, compiled kernel)
GROUP_MAX_UNION_SHARE = 0.7


_GROUP_WINDOW = 512  # queries grouped within windows of this many (the similarity matrix stays small)


def _groups(queries64: np.ndarray, size: int) -> list[list[int]]:
    """The queries ``(B, d)`` in groups of up to ``size``: the first query left with its
    ``size − 1`` most similar ones left (float32 cosine), within windows of 512 queries."""
    out = []
    for w in range(0, len(queries64), _GROUP_WINDOW):
        q = queries64[w : w + _GROUP_WINDOW].astype(np.float32)
        # one BLAS thread: OpenBLAS's threads spin after a threaded product and slowed the
        # next search's FAISS (IVF) threads 1.6x on two cores
        with one_blas_thread():
            sim = q @ q.T
        left = np.ones(len(q), bool)
        for a in range(len(q)):
            if not left[a]:
                continue
            left[a] = False
            cand = np.flatnonzero(left)
            pick = cand[np.argsort(-sim[a, cand], kind="stable")[: size - 1]]
            left[pick] = False
            out.append([w + a, *(w + pick).tolist()])
    return out


def _grouped_topk(
    keys: np.ndarray,
    rows: list[np.ndarray],
    queries64: np.ndarray,
    ids: np.ndarray,
    k: int,
    n_threads: int,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`_one` for a batch of ordinary shortlists ``rows`` (sorted, distinct), with no
    float32 prefilter: similar queries shortlist many of the same rows (at batch 256 on the
    paper's memory, groups of four read 70 % of the rows their queries read one by one), so
    each group's distinct rows are read once and multiplied by all its queries (the compiled
    kernel, or numpy's widened blocks and one small float64 matrix product each). The products
    sum in another order than a matrix-vector product; :func:`correctly_rounded` makes the
    scores the same."""
    out: list = [None] * len(rows)

    def work(grp: list[int]) -> None:
        union = np.unique(np.concatenate([rows[i] for i in grp]))
        if len(union) > GROUP_MAX_UNION_SHARE * sum(len(rows[i]) for i in grp):
            for i in grp:  # the queries share few rows: one product per query
                s64 = _dots64(keys, rows[i], queries64[i : i + 1])[:, 0]
                out[i] = _top(keys, rows[i], s64, queries64[i], ids, k)
            return
        table = _dots64(keys, union, queries64[grp])
        for j, i in enumerate(grp):
            at = np.searchsorted(union, rows[i])
            out[i] = _top(keys, rows[i], table[at, j], queries64[i], ids, k)

    with one_blas_thread() if not kernels.available() else nullcontext():
        each(_groups(queries64, GROUP_QUERIES), work, n_threads)
    return out


def _matrix_topk(
    keys: np.ndarray, matrix: np.ndarray, queries64: np.ndarray, ids: np.ndarray, k: int, n_threads: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`canonical_topk` of shortlists that come as one matrix ``(B, m)`` of distinct rows
    per query (a FAISS search), the whole batch at once: one compiled call per thread for the
    float64 sums, then the rounding and the (−score, id) order of every query together, so a
    query costs no Python of its own (at batch 1 that was as long as FAISS's search). ``None``
    where a query repeats a row (the caller's general path merges the copies)."""
    rows = np.sort(matrix, axis=1)
    b, m = rows.shape
    if m > 1 and bool((rows[:, 1:] == rows[:, :-1]).any()):
        return None
    lo, hi = int(rows[:, 0].min()), int(rows[:, -1].max())
    if lo < 0 or hi >= len(keys):
        raise ConfigError(
            f"an index returned row {lo if lo < 0 else hi}, outside the memory's {len(keys)} rows"
        )
    if m < k:
        raise ConfigError(f"an index returned {m} distinct rows for query 0, fewer than k={k}")
    if mapped(keys):  # a file on disk: ask for every row at once
        prefetch(keys, np.unique(rows) if b > 1 else rows[0])
    q = np.ascontiguousarray(queries64, np.float64)
    # queries split across the pool; fewer queries than threads stay on this one (handing a
    # few hundred rows to the pool costs more than their sums: 0.4 against 0.16 ms at batch 1)
    if n_threads > 1 and b >= n_threads and not current_thread().name.startswith(POOL_PREFIX):
        parts = [p for p in np.array_split(np.arange(b), n_threads) if len(p)]
        spans = [(int(p[0]), int(p[-1]) + 1) for p in parts]
        done = thread_pool().map(
            lambda s: kernels.gather_dot64_each(keys, rows[s[0] : s[1]], q[s[0] : s[1]]), spans
        )
        got = [g for g in done if g is not None]
        s64: np.ndarray | None = np.concatenate(got) if len(got) == len(spans) else None
    else:
        s64 = kernels.gather_dot64_each(keys, rows, q)
    if s64 is None:  # keys the kernel cannot read (not C-contiguous float32): the general path
        return None
    s32 = correctly_rounded_each(keys, rows, q, s64)
    order = np.lexsort((ids[rows], -s32), axis=-1)[:, :k]
    at = np.arange(b)[:, None]
    return rows[at, order], s32[at, order]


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
    pool_threads = _CPUS if threads is None else max(1, threads)
    matrix = getattr(shortlists, "matrix", None)
    if matrix is not None and kernels.available() and 0 < matrix.shape[1] < SHARED_MIN_ROWS:
        whole = _matrix_topk(keys, matrix, queries64, ids, k, pool_threads)
        if whole is not None:
            return whole
    if likely is None:
        likely = getattr(shortlists, "likely", None)
    out_rows = np.empty((b, k), dtype=np.int64)
    out_scores = np.empty((b, k), dtype=np.float32)
    n_threads = min(b, pool_threads)
    dist = [_distinct(shortlists[i], None if likely is None else likely[i]) for i in range(b)]
    for i, (r, _) in enumerate(dist):
        _check(keys, r, k, i)
    if mapped(keys):  # a file on disk: ask for every row at once
        prefetch(keys, np.unique(np.concatenate([r for r, _ in dist])) if b > 1 else dist[0][0])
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

    ordinary = [i for i in todo if len(dist[i][0]) < SHARED_MIN_ROWS]
    if len(ordinary) >= GROUP_MIN_QUERIES:
        done = _grouped_topk(keys, [dist[i][0] for i in ordinary], queries64[ordinary], ids, k, n_threads)
        for i, (r, s) in zip(ordinary, done):
            out_rows[i], out_scores[i] = r, s
        todo = sorted(set(todo) - set(ordinary))

    if len(todo) == 1:  # a lone query: a long shortlist's rows across the pool
        i = todo[0]
        out_rows[i], out_scores[i] = _one(keys, dist[i][0], queries64[i], ids, k, dist[i][1], pool_threads)
        todo = []

    def work(i: int) -> None:
        out_rows[i], out_scores[i] = _one(keys, dist[i][0], queries64[i], ids, k, dist[i][1])

    each(todo, work, n_threads)
    return out_rows, out_scores
