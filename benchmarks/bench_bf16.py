"""The torch bf16 index against ``faiss.knn`` at batches 64 and 256 on the paper-scale memory of
``benchmarks/paper_memory.py`` (a focused re-run of two rows of bench_indexes.py), over all
8,192 dimensions and in a 1,024-d principal basis (``dim=1024``), with the
time of its two stages (the bf16 shortlist, the canonical re-score), the (query, row) pairs the
re-score reads and how many of them the bf16 stage marked likely. The two are timed in turns,
five calls each: ``speedup`` is the ratio of their medians, ``speedup_min`` the smallest ratio of
one turn.

    python benchmarks/bench_bf16.py

Writes benchmarks/results/bench_bf16.json.
"""

from __future__ import annotations

import time

import numpy as np
from _common import median_time, print_table, write_json  # the script folder is on sys.path
from paper_memory import load  # noqa: E402

import trajmem  # noqa: E402
from trajmem.index import canonical_topk  # noqa: E402

K = 300
REPEAT = 5
DIM = 1024  # the projected variant: bf16 coordinates in a 1,024-d principal basis


def interleaved(a, b, repeat: int) -> tuple[list[float], list[float]]:
    """Seconds of ``repeat`` calls of ``a`` and of ``b``, taken in turns (after one warm-up
    call of each)."""
    a(), b()
    ta, tb = [], []
    for _ in range(repeat):
        for fn, out in ((a, ta), (b, tb)):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return ta, tb


def main() -> dict:
    import faiss
    import torch
    from threadpoolctl import threadpool_limits

    threads = torch.get_num_threads()
    faiss.omp_set_num_threads(threads)
    threadpool_limits(threads)
    pm = load()
    mem = trajmem.TrajectoryMemory.from_keys(pm.keys, pm.trajectories, fingerprint=pm.fingerprint)
    rows = []
    for variant, extra in (("all dims", {}), (f"dim {DIM}", {"dim": DIM})):
        mem.add_index("torch:bfloat16-pca" if extra else "torch:bfloat16", name="bf16", **extra)
        idx, ids = mem.index("bf16"), mem.ids
        for b in (64, 256):
            q = pm.query_keys[np.arange(b) % len(pm.query_keys)]
            exact = mem.search(q, K, unchecked=True)
            res = mem.search(q, K, unchecked=True, index="bf16")
            same = float(np.mean([np.array_equal(x, y) for x, y in zip(res.ids, exact.ids)]))
            same *= float(np.array_equal(res.scores, exact.scores))
            # the two contenders alternate, so that a slower moment of this shared machine (its
            # memory bandwidth varies by tens of percent within minutes) falls on both alike
            t_knn, t_bf = interleaved(
                lambda q=q: faiss.knn(q, mem.keys, K, metric=faiss.METRIC_INNER_PRODUCT),
                lambda q=q: mem.search(q, K, unchecked=True, index="bf16"),
                repeat=REPEAT,
            )
            # the two stages of that search on their own: the bf16 shortlist, the canonical re-score
            short = idx.shortlists(q, K)
            t_short = median_time(lambda q=q: idx.shortlists(q, K), repeat=3)
            q64 = q.astype(np.float64)
            t_re = median_time(lambda: canonical_topk(mem.keys, short, q64, ids, K), repeat=3)
            rows.append(
                {
                    "bf16": variant,
                    "batch": b,
                    "faiss.knn_ms": 1e3 * float(np.median(t_knn)),
                    "torch_bf16_ms": 1e3 * float(np.median(t_bf)),
                    "speedup": float(np.median(t_knn) / np.median(t_bf)),
                    "speedup_min": float(np.min(np.asarray(t_knn) / np.asarray(t_bf))),
                    "faiss.knn_turns_ms": [1e3 * t for t in t_knn],
                    "torch_bf16_turns_ms": [1e3 * t for t in t_bf],
                    "identical_top300": same,
                    "shortlist_ms": 1e3 * t_short,
                    "rescore_ms": 1e3 * t_re,
                    "pairs": int(sum(len(r) for r in short)),
                    "likely": int(sum(int(h.sum()) for h in short.likely)),
                }
            )
        mem.drop_index("bf16")
        idx = short = None
    cols = ["bf16", "batch", "faiss.knn_ms", "torch_bf16_ms", "speedup", "speedup_min", "identical_top300"]
    table = print_table(rows, cols + ["shortlist_ms", "rescore_ms", "pairs", "likely"])
    payload = {"rows": rows, "table": table, "threads": threads, "n": len(mem)}
    write_json("bench_bf16", payload)
    return payload


if __name__ == "__main__":
    main()
