"""Exact search at paper scale: trajmem's flat index against the bandwidth floor, faiss.knn
and naive numpy, in one run.

    python benchmarks/bench_search.py            # N = 110,335, d = 8,192 (3.6 GB), k = 300
    python benchmarks/bench_search.py --n 20000  # a quicker look

Keys are seeded random unit vectors (speed does not depend on their values). Prints a table
with ratios and writes ``benchmarks/results/bench_search.json``.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from _common import median_time, peak_bytes, print_table, write_json  # the script folder is on sys.path
from threadpoolctl import threadpool_limits

import trajmem  # noqa: E402


def random_unit_keys(n: int, d: int, seed: int = 42) -> np.ndarray:
    rng = np.random.default_rng(seed)
    keys = np.empty((n, d), dtype=np.float32)
    step = 8192
    for s in range(0, n, step):
        block = rng.standard_normal((min(step, n - s), d), dtype=np.float32)
        block /= np.linalg.norm(block, axis=1, keepdims=True)
        keys[s : s + step] = block
    return keys


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=110_335)
    ap.add_argument("--dim", type=int, default=8192)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    threads = args.threads
    keys = random_unit_keys(args.n, args.dim)
    traj = np.zeros((args.n, 8, 3), dtype=np.float32)  # geometry does not matter for speed
    latent_shape = (8, args.dim // 8)
    mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint="bench", latent_shape=latent_shape)
    keys = mem.keys  # the memory's own (normalised) copy; free the input
    gb = keys.nbytes / 1e9
    pool = ThreadPoolExecutor(threads)

    def floor():
        step = 4096
        list(pool.map(lambda s: keys[s : s + step].max(), range(0, len(keys), step)))

    try:
        import faiss

        faiss.omp_set_num_threads(threads)
    except ImportError:
        faiss = None

    rows = []
    with threadpool_limits(threads):
        t_floor = median_time(floor, args.repeat)
        rows.append(
            {
                "method": "bandwidth floor (one read pass)",
                "batch": "-",
                "ms": 1e3 * t_floor,
                "GB/s": gb / t_floor,
            }
        )
        for b in args.batches:
            rng = np.random.default_rng(7 + b)
            q = random_unit_keys(b, args.dim, seed=100 + b)
            q = (q + 0.05 * rng.standard_normal(q.shape, dtype=np.float32)).astype(np.float32)
            query = trajmem.Query(q, "bench")
            t_tm = median_time(lambda: mem.search(query, args.k), args.repeat)
            res = mem.search(query, args.k)
            peak = peak_bytes(lambda: mem.search(query, args.k))
            entry = {
                "method": "trajmem flat",
                "batch": b,
                "ms": 1e3 * t_tm,
                "peak_extra_MB": peak / 1e6,
                "peak_vs_keys": 1 + peak / keys.nbytes,
            }
            qn = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)

            def naive():
                s = qn @ keys.T
                return np.argsort(-s, axis=1)[:, : args.k]

            t_np = median_time(naive, max(2, args.repeat // 2))
            entry["vs_floor"] = t_tm / t_floor
            entry["vs_numpy"] = t_tm / t_np
            if faiss is not None:
                t_fa = median_time(
                    lambda: faiss.knn(qn, keys, args.k, metric=faiss.METRIC_INNER_PRODUCT), args.repeat
                )
                entry["vs_faiss"] = t_tm / t_fa
                _, fi = faiss.knn(qn, keys, args.k, metric=faiss.METRIC_INNER_PRODUCT)
                entry["agree_faiss"] = float(
                    np.mean([len(np.intersect1d(a, c)) / args.k for a, c in zip(res.ids, fi)])
                )
            rows.append(entry)
            rows.append({"method": "numpy matmul + argsort", "batch": b, "ms": 1e3 * t_np})
            if faiss is not None:
                rows.append({"method": "faiss.knn", "batch": b, "ms": 1e3 * t_fa})
    print(f"\nN = {args.n:,}, d = {args.dim:,} ({gb:.2f} GB float32), k = {args.k}, threads = {threads}\n")
    table = print_table(
        rows,
        ["method", "batch", "ms", "GB/s", "vs_floor", "vs_faiss", "vs_numpy", "peak_vs_keys", "agree_faiss"],
    )
    payload = {"n": args.n, "dim": args.dim, "k": args.k, "threads": threads, "rows": rows, "table": table}
    write_json("bench_search", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
