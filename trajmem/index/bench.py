"""How good an approximate index is on a user's own memory: recall against exact search,
latency at several batch sizes, build time and bytes (``trajmem bench MEMORY``)."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, is_dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError


def recall_at_k(approx_ids: object, exact_ids: object) -> float:
    """Mean share of the exact top-K ids that the approximate top-K holds, ``(B, K)`` each."""
    a, e = np.asarray(approx_ids), np.asarray(exact_ids)
    if a.shape != e.shape or a.ndim != 2:
        raise ConfigError(f"approx {a.shape} and exact {e.shape} ids must be (B, K) of one shape")
    return float(np.mean([len(np.intersect1d(x, y)) / e.shape[1] for x, y in zip(a, e)]))


@dataclass(frozen=True)
class IndexReport:
    """One index measured on one memory. Latencies in milliseconds per batch (median)."""

    index: str
    recall: float
    identical: float  # share of queries whose top-K ids and scores equal exact search's
    build_s: float
    latency_ms: dict[int, float]
    index_bytes: int
    params: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["latency_ms"] = {str(b): v for b, v in self.latency_ms.items()}
        return d


def _median_ms(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def holdout_queries(mem: Any, n: int = 64, *, seed: int = 42) -> tuple[np.ndarray, np.ndarray]:
    """``(keys (n, d), ids (n,))``: ``n`` memory rows (seeded) to use as queries that exclude
    themselves, when a user has no held-out queries of their own."""
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(len(mem), size=min(n, len(mem)), replace=False))
    return np.asarray(mem.keys[rows], np.float32), np.asarray(mem.ids[rows])


def bench_indexes(
    mem: Any,
    specs: Sequence[str],
    queries: np.ndarray,
    k: int,
    *,
    exclude_ids: np.ndarray | None = None,
    batches: Sequence[int] = (1, 64),
    repeat: int = 3,
    params: Mapping[str, Any] | None = None,
    build_params: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[IndexReport]:
    """Measure every index of ``specs`` (``"flat"``, ``"reduced"``, ``"torch"``,
    ``"faiss:<factory>"``) on ``mem`` with unit query keys ``queries (Q, d)``.

    ``exclude_ids (Q,)`` gives each query a memory id it must not return (holdout rows).
    Indexes not yet on the memory are built with ``build_params[spec]`` and timed.
    """
    q = np.ascontiguousarray(queries, dtype=np.float32)
    excl = None if exclude_ids is None else {"ids": [np.array([i]) for i in exclude_ids]}

    def search(spec: str, qq: np.ndarray, ex) -> Any:
        return mem.search(qq, k, unchecked=True, index=spec, exclude=ex, params=(params or {}).get(spec))

    exact = search("flat", q, excl)
    reports = []
    for spec in specs:
        t0 = time.perf_counter()
        if spec != "flat" and spec not in mem.indexes:
            mem.add_index(spec, **dict((build_params or {}).get(spec, {})))
        build_s = time.perf_counter() - t0
        try:
            res = search(spec, q, excl)
        except ConfigError:
            if excl is None:
                raise
            excl_used = None  # an index without exclusions (FAISS): compare against exact without
            res, ref = search(spec, q, None), search("flat", q, None)
        else:
            excl_used, ref = excl, exact
        same = np.mean(
            [
                np.array_equal(a, b) and np.array_equal(c, d)
                for a, b, c, d in zip(res.ids, ref.ids, res.scores, ref.scores)
            ]
        )
        lat = {}
        for b in batches:
            qb = q[np.arange(b) % len(q)]
            eb = None if excl_used is None else {"ids": [excl_used["ids"][i % len(q)] for i in range(b)]}
            lat[int(b)] = _median_ms(lambda qb=qb, eb=eb, spec=spec: search(spec, qb, eb), repeat)
        idx = None if spec == "flat" else mem.index(spec)
        reports.append(
            IndexReport(
                index=spec,
                recall=recall_at_k(res.ids, ref.ids),
                identical=float(same),
                build_s=build_s,
                latency_ms=lat,
                index_bytes=int(mem.keys.nbytes if idx is None else idx.nbytes),
                params=_fields((params or {}).get(spec)),
            )
        )
    return reports


def _fields(params: Any) -> dict[str, Any]:
    """Per-call parameters as a plain dict for the report (a SearchParams or a mapping)."""
    if params is None:
        return {}
    if is_dataclass(params) and not isinstance(params, type):
        return {k: v for k, v in asdict(params).items() if v is not None}
    return dict(params)
