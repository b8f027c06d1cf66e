"""The exact flat index: float32 BLAS over memory-bounded chunks of rows, then canonical scores.

Every row whose float32 score lies within :func:`shortlist_slack` of the K-th float32 score is
kept, so the shortlist always holds the exact top-K (and every row tying with the K-th) and the
canonical re-score makes the result independent of chunking and threading.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from threading import Lock, current_thread

import numpy as np

from ..errors import ConfigError, ShapeError
from .base import Capabilities, FlatParams, SearchParams, Shortlists
from .canonical import canonical_topk
from .filters import RowFilter
from .pool import POOL_PREFIX, one_blas_thread, thread_pool
from .rounding import shortlist_slack

#: Scans of at least this many (row, query) scores are split across the cores.
PARALLEL_SCAN_MIN = 1 << 20
CPUS = os.cpu_count() or 1  # read once: a syscall per search otherwise


def default_chunk_rows(n: int, batch: int, threads: int = 1, width: int = 2048) -> int:
    """Rows scored per block. One query streams the keys through gemv in large blocks; a
    batch on one thread uses blocks of about 2,048 rows, where ``block @ queries.T`` runs at
    the speed of FAISS's own blocked GEMM (256 rows: 10 % slower; 16,384 and more: 5–15 %
    slower); a batch scanned on several threads, blocks of 4 MB of keys, at least 512 rows
    (one-threaded GEMM of each block; at 1 M × 2,048 on AVX2, 512 rows were the fastest or
    within noise of it from batch 2 to 256, 2,048 rows 5–25 % slower at batch 2–8; over
    128-wide projected keys 8,192 rows were 25 % faster than 512: fewer, larger products), and
    at most 4 MB of scores (over 16-wide keys at batch 64: 16,384 rows, 93 ms against 129 ms
    for 65,536, whose 16 MB score block left the cache)."""
    if batch == 1:
        return int(min(n, 1 << 18))
    if threads > 1:
        return int(min(n, max(512, (1 << 20) // max(1, width)), max(512, (1 << 20) // batch)))
    return int(min(n, max(2048, (1 << 17) // batch)))


class _Pool:
    """Candidate (query, row, float32 score) triples of a batch, pruned to the slack band.

    After each prune every query keeps exactly the rows whose score is at least its current
    threshold: its K-th best score so far minus the slack. Thresholds only rise, so a row
    dropped once could never have entered the final shortlist.
    """

    def __init__(self, batch: int, k: int, slack: np.float32) -> None:
        self.b, self.k, self.slack = batch, k, slack
        self.thr = np.full(batch, np.finfo(np.float32).min, dtype=np.float32)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.size = 0
        self.pruned_size = 0

    def add(self, scores: np.ndarray, start: int) -> None:
        """Add the entries of a ``(C, B)`` block (rows ``start..``) at or above the thresholds."""
        if not self.size and len(scores) >= self.k:
            # a fresh pool: the block's own K-th best per query bounds the scan's from below, so
            # the first block adds ~K rows per query instead of all C (then sorted in a prune)
            kth = np.partition(scores, len(scores) - self.k, axis=0)[len(scores) - self.k]
            np.maximum(self.thr, kth - self.slack, out=self.thr)
        # flatnonzero of the C-ordered mask: np.nonzero of a 2-d mask is 15x slower
        hits = np.flatnonzero(scores >= self.thr[None, :])
        if len(hits):
            r, q = np.divmod(hits, scores.shape[1])
            self.parts.append((q, r + start, scores.ravel()[hits]))
            self.size += len(r)
            if self.size > 2 * self.pruned_size + self.b * self.k:
                self.prune()

    def _merged(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.parts:
            e = np.empty(0, np.int64)
            return e, e, np.empty(0, np.float32)
        if len(self.parts) > 1:
            q, r, s = (np.concatenate(x) for x in zip(*self.parts))
            self.parts = [(q, r, s)]
        return self.parts[0]

    def prune(self) -> None:
        q, r, s = self._merged()
        order = np.argsort(q, kind="stable")  # radix sort on the query index
        q, r, s = q[order], r[order], s[order]
        bounds = np.searchsorted(q, np.arange(self.b + 1))
        floor = np.finfo(np.float32).min
        for i in range(self.b):
            lo, hi = bounds[i], bounds[i + 1]
            if hi - lo >= self.k:
                kth = np.partition(s[lo:hi], hi - lo - self.k)[hi - lo - self.k]
                self.thr[i] = max(self.thr[i], np.float32(kth - self.slack), floor)
        keep = s >= self.thr[q]
        self.parts = [(q[keep], r[keep], s[keep])]
        self.size = self.pruned_size = int(keep.sum())

    def shortlists(self) -> list[np.ndarray]:
        return [r for r, _ in self.shortlists_with_scores()]

    def shortlists_with_scores(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per query, its rows and their float32 scores."""
        self.prune()
        q, r, s = self._merged()
        bounds = np.searchsorted(q, np.arange(self.b + 1))
        return [(r[bounds[i] : bounds[i + 1]], s[bounds[i] : bounds[i + 1]]) for i in range(self.b)]


def flat_shortlists(
    keys: np.ndarray,
    queries32: np.ndarray,
    k: int,
    *,
    row_filter: RowFilter | None = None,
    chunk_rows: int | None = None,
) -> list[np.ndarray]:
    """Per query, the rows (int64) whose float32 score may place them in the exact top-``k``.

    ``keys (N, d)`` float32 unit rows (may be a memory map), ``queries32 (B, d)`` float32.
    The working set is one ``(chunk_rows, B)`` score block plus the candidate pool per scan
    thread (:func:`scan`).
    """
    slack = np.float32(shortlist_slack(keys.shape[1]))
    return scan(keys, queries32, k, slack, row_filter=row_filter, chunk_rows=chunk_rows).shortlists()


def scan(
    keys: np.ndarray,
    queries32: np.ndarray,
    k: int,
    slack: np.float32,
    *,
    row_filter: RowFilter | None = None,
    chunk_rows: int | None = None,
) -> _Pool:
    """The pool of every (query, row, float32 score) within ``slack`` of each query's running
    K-th score over ``keys (N, w) @ queries32 (B, w).T`` (the flat index's scan; the reduced
    index's over its projected keys). A batch over many rows is scanned on every core at once,
    each thread taking the next block (so the keys are still read front to back) with
    one-threaded BLAS and its own pool: OpenBLAS's own threading of a ``(C, w) @ (w, B)``
    product synchronises per block and leaves the pool's selection on one core (7–12 % slower
    at 1 M × 2,048, batch 64, AVX2)."""
    n = keys.shape[0]
    b = len(queries32)
    q_t = np.ascontiguousarray(queries32.T) if b > 1 else queries32[0]
    threads = scan_threads(n, b, keys.shape[1]) if chunk_rows is None else 1
    chunk = default_chunk_rows(n, b, threads, keys.shape[1]) if chunk_rows is None else int(chunk_rows)
    starts = iter(range(0, n, chunk))
    pools = [_Pool(b, k, slack) for _ in range(threads)]
    lock = Lock()

    def work(i: int) -> None:
        pool = pools[i]
        buf = np.empty((min(chunk, n), b) if b > 1 else min(chunk, n), dtype=np.float32)
        while True:
            with lock:
                start = next(starts, None)
            if start is None:
                return
            block = keys[start : start + chunk]
            scores = np.matmul(block, q_t, out=buf[: len(block)])  # no fresh pages per block
            if b == 1:
                scores = scores[:, None]
            if row_filter is not None:
                row_filter.apply(scores.T, start)
            pool.add(scores, start)

    if threads == 1:
        work(0)
    else:
        with one_blas_thread():
            list(thread_pool().map(work, range(threads)))
    return _merge(pools)


def scan_threads(n: int, batch: int, width: int = 2048) -> int:
    """Threads that scan a batch: every core once the scan is large enough to be worth it (one
    inside a worker of the shared pool, which must not wait on its own pool)."""
    if batch == 1 or n * batch < PARALLEL_SCAN_MIN or current_thread().name.startswith(POOL_PREFIX):
        return 1
    return max(1, min(CPUS, n // (4 * default_chunk_rows(n, batch, CPUS, width))))


def _merge(pools: list[_Pool]) -> _Pool:
    """One pool of the candidates of several: each pool's thresholds are lower bounds of the
    whole scan's (its K-th best over fewer rows), so their maximum is one too."""
    first = pools[0]
    for other in pools[1:]:
        first.parts.extend(other.parts)
        first.size += other.size
        np.maximum(first.thr, other.thr, out=first.thr)
    return first


class FlatIndex:
    """Exact search over the memory's own keys (no extra structure); per call
    :class:`~trajmem.index.FlatParams` (``chunk_rows``)."""

    name = "flat"
    params_type = FlatParams
    capabilities = Capabilities(exact=True, persists=False)

    def __init__(self, keys: np.ndarray, *, chunk_rows: int | None = None) -> None:
        self.keys = keys
        self.chunk_rows = chunk_rows

    def __repr__(self) -> str:
        return f"FlatIndex('flat': {len(self.keys):,} keys of {self.keys.shape[1]:,} dims, exact)"

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        if params is not None and not isinstance(params, FlatParams):
            raise ConfigError(f"the flat index takes FlatParams(chunk_rows=), got {params!r}")
        chunk = self.chunk_rows if params is None or params.chunk_rows is None else params.chunk_rows
        return Shortlists(flat_shortlists(self.keys, queries32, k, row_filter=row_filter, chunk_rows=chunk))


@dataclass(frozen=True, eq=False)
class KnnResult:
    """What :func:`knn` returns: ``ids (B, k)`` int64 and ``scores (B, k)`` float32 canonical
    inner products, each row sorted by (−score, id)."""

    ids: np.ndarray
    scores: np.ndarray


def knn(
    queries: np.ndarray,
    keys: np.ndarray,
    k: int,
    *,
    ids: np.ndarray | None = None,
    chunk_rows: int | None = None,
) -> KnnResult:
    """Exact top-``k`` of each query by inner product, canonical scores: queries first, keys
    second, as ``faiss.knn(xq, xb, k)`` (which returns ``(D, I)``; this returns a
    :class:`KnnResult` with ``.ids`` and ``.scores``).

    ``queries (B, d)`` and ``keys (N, d)`` should be unit rows (float32). ``ids`` are row
    numbers unless ``ids (N,)`` is given. The reference every approximate index is checked
    against.
    """
    from .._validate import as_float_array, as_ids, as_query_batch, check_finite, check_k

    keys = as_float_array(keys, "keys", np.float32)
    if keys.ndim != 2 or keys.shape[0] == 0:
        raise ShapeError(f"keys must be (N, d) with N >= 1, got shape {keys.shape}")
    check_finite(keys, "keys")
    queries = as_query_batch(queries, keys.shape[1], name="queries")
    k = check_k(k, len(keys), "len(keys)")
    ids_arr = np.arange(len(keys), dtype=np.int64) if ids is None else as_ids(ids, len(keys))
    if chunk_rows is not None and (
        isinstance(chunk_rows, bool) or not isinstance(chunk_rows, (int, np.integer)) or chunk_rows < 1
    ):
        raise ConfigError(f"chunk_rows must be a positive integer, got {chunk_rows!r}")
    q32 = as_float_array(queries, "queries", np.float32)  # keys are float32: so must queries be
    short = flat_shortlists(keys, q32, k, chunk_rows=chunk_rows)
    rows, scores = canonical_topk(keys, short, np.asarray(queries, np.float64), ids_arr, k)
    return KnnResult(ids=ids_arr[rows], scores=scores)
