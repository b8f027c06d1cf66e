"""Approximate search through a FAISS IVF index: trajmem's queries per second against raw
FAISS on the same index at equal recall (the same lists probed), batch 1 and batch 64.

    python benchmarks/bench_ivf.py                       # 200,000 x 1,024 structured keys
    python benchmarks/bench_ivf.py --rows 50000 --dim 256   # a quick look

trajmem asks the index for its shortlist (``ceil(α·K)`` rows; α defaults to 1 for
``IVF…,Flat``) and re-scores it canonically (float64, ties by id); raw FAISS returns its own
float32 top-K. Recall@K of both against the exact top-K; the ratio is raw FAISS's time over
trajmem's (1.0: as fast), each the median of ``--turns`` turns taken alternately. Writes
``benchmarks/results/bench_ivf.json``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path

import trajmem
from trajmem.keys import normalize


def structured(rows: int, dim: int, queries: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit keys that are a smooth function of 16 numbers (as trajectory keys are) and noisy
    queries near them (seed 42)."""
    rng = np.random.default_rng(42)
    w = rng.standard_normal((16, dim)).astype(np.float32) / 2
    keys = np.empty((rows, dim), np.float32)
    for s in range(0, rows, 20_000):
        c = rng.standard_normal((min(20_000, rows - s), 16)).astype(np.float32)
        keys[s : s + len(c)] = normalize(np.tanh(c @ w), "flat", (1, dim))
    q = np.tanh(rng.standard_normal((queries, 16)).astype(np.float32) @ w)
    q = normalize(q + 0.05 * rng.standard_normal((queries, dim)), "flat", (1, dim)).astype(np.float32)
    return keys, q


def main(argv: list[str] | None = None) -> dict:
    import faiss

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=200_000)
    ap.add_argument("--dim", type=int, default=1024)
    ap.add_argument("--lists", type=int, default=1024)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--turns", type=int, default=5, help="timed turns per setting (median reported)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    k, spec = a.k, f"faiss:IVF{a.lists},Flat"
    keys, q = structured(a.rows, a.dim, 64)
    mem = trajmem.TrajectoryMemory.from_keys(keys, np.zeros((a.rows, 8, 3), np.float32), fingerprint="bench")
    exact = mem.search(q, k, unchecked=True).ids
    t0 = time.perf_counter()
    index = mem.add_index(spec, directory=False, train_rows=min(a.rows, 50_000))
    build_s = time.perf_counter() - t0

    def recall(ids: np.ndarray) -> float:
        return float(np.mean([len(np.intersect1d(x, y)) / k for x, y in zip(ids, exact)]))

    rows = []
    for batch in (1, 64):
        for nprobe in (8, 16, 32, 64):
            p = faiss.SearchParametersIVF()
            p.nprobe = nprobe
            params = trajmem.IVFParams(nprobe=nprobe)

            def raw(qq, p=p):
                return index.index.search(qq, k, params=p)[1]

            def ours(qq, params=params):
                return mem.search(qq, k, unchecked=True, index=spec, params=params).ids

            out: dict[str, tuple[float, float]] = {}
            times: dict[str, list[float]] = {"faiss": [], "trajmem": []}
            for fn in (raw, ours):
                fn(q[:batch])  # warm
            for _ in range(a.turns):  # in turns, so a drift of the machine hits both alike
                for name, fn in (("faiss", raw), ("trajmem", ours)):
                    t0 = time.perf_counter()
                    ids = np.concatenate([fn(q[i : i + batch]) for i in range(0, 64, batch)])
                    times[name].append((time.perf_counter() - t0) / 64)
                    out[name] = (float(np.median(times[name])), recall(ids))
            rows.append({"batch": batch, "nprobe": nprobe, "recall faiss": out["faiss"][1],
                         "recall trajmem": out["trajmem"][1], "faiss ms/q": 1e3 * out["faiss"][0],
                         "trajmem ms/q": 1e3 * out["trajmem"][0],
                         "ratio (faiss/trajmem time)": out["faiss"][0] / out["trajmem"][0]})  # fmt: skip
    print(f"\n{a.rows:,} x {a.dim:,} keys, {spec} (built in {build_s:.1f} s), k = {k}, alpha {index.alpha:g}")
    table = print_table(rows, list(rows[0]))
    payload = {"rows": a.rows, "dim": a.dim, "spec": spec, "k": k, "alpha": index.alpha,
               "turns": a.turns, "build_s": build_s, "results": rows, "table": table}  # fmt: skip
    write_json("bench_ivf", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
