"""Sharded memories on Dask: build and search throughput against the number of workers, and
against one process without Dask, on this machine (2 cores).

    python benchmarks/bench_sharded.py                   # 200,000 generated trajectories
    python benchmarks/bench_sharded.py --n 50000         # a quick look

Trajectories: ``trajmem.synth`` (seed 42) in a chunked zarr array; Fourier keys (8 × 32 =
256-d); shards of ``--shard-rows`` rows. Search: 64 queries, k = 300, exact, and with the
reduced index (dim 128, alpha 4, built per shard on first use; recall@300 against exact). Every exact sharded
result is checked against the single in-process memory (ids and scores identical). Also
prints the measured constants of the cost model in README.md. Writes
benchmarks/results/bench_sharded.json.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import median_time, print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem.sharded import ShardedMemory, build_sharded  # noqa: E402

# Fourier keys of 256 dimensions do not compress like the paper's 8,192-d learned keys (no
# projection reaches recall 0.999 at alpha <= 8 here), so the reduced index gets fixed
# parameters: this row measures the sharded code path and its cost, not the index's quality.
REDUCED = {"dim": 128, "alpha": 4.0}


def _row(
    setup: str, workers: int, n: int, build_s: float, search_s: float, nq: int, same: bool, reduced_s: float
) -> dict:
    """One table row: build and search throughput (exact and reduced) of one setup."""
    return {
        "setup": setup,
        "workers": workers,
        "build_s": build_s,
        "build_rows_per_s": n / build_s,
        "search_ms": 1e3 * search_s,
        "queries_per_s": nq / search_s,
        "identical": same,
        "reduced_ms": 1e3 * reduced_s,
    }


def _recall(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.mean([len(np.intersect1d(a, b)) / len(b) for a, b in zip(got, want)]))


def main(argv: list[str] | None = None) -> dict:
    import zarr
    from distributed import Client, LocalCluster

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--shard-rows", type=int, default=25_000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="trajmem-sharded-"))
    try:
        s = trajmem.synth.generate(a.n + 64, seed=42)
        traj, q_traj = s.future[: a.n], s.future[a.n :]
        src = tmp / "traj.zarr"
        arr = zarr.create_array(str(src), shape=traj.shape, chunks=(a.shard_rows, 8, 3), dtype="float32")
        arr[:] = traj
        enc = trajmem.encoders.FourierEncoder()
        q = trajmem.Query(enc.encode(q_traj), enc.fingerprint)
        rows = []
        t0 = time.perf_counter()
        single = trajmem.TrajectoryMemory.build(traj, enc, progress=False)
        build_single = time.perf_counter() - t0
        ref = single.search(q, 300)
        search_single = median_time(lambda: single.search(q, 300), repeat=5)
        single.add_index("reduced", directory=False, **REDUCED)
        red = single.search(q, 300, index="reduced")
        red_single = median_time(lambda: single.search(q, 300, index="reduced"), repeat=5)
        rows.append(
            _row("one process, one memory", 1, a.n, build_single, search_single, len(q), True, red_single)
            | {"reduced_recall": _recall(red.ids, ref.ids)}
        )
        for workers in (1, 2):
            root = tmp / f"sharded-{workers}"
            with (
                LocalCluster(
                    n_workers=workers, threads_per_worker=1, dashboard_address=None, silence_logs=40
                ) as lc,
                Client(lc) as client,
            ):
                t0 = time.perf_counter()
                rep = build_sharded(src, enc, root, shard_rows=a.shard_rows, client=client)
                bs = time.perf_counter() - t0
                sm = ShardedMemory.open(root, client=client)
                res = sm.search(q, 300)  # warm: every worker loads its shards
                same = bool(np.array_equal(res.ids, ref.ids) and np.array_equal(res.scores, ref.scores))
                ss = median_time(lambda sm=sm: sm.search(q, 300), repeat=5)
                sm.add_index("reduced", **REDUCED)  # built on the workers that hold the shards
                kw = {"index": "reduced"}
                red = sm.search(q, 300, **kw)
                rs = median_time(lambda sm=sm: sm.search(q, 300, **kw), repeat=5)
            setup = f"Dask, {workers} worker process(es), {rep.shards} shards"
            rows.append(
                _row(setup, workers, a.n, bs, ss, len(q), same, rs)
                | {"reduced_recall": _recall(red.ids, ref.ids)}
            )
        shard_bytes = a.shard_rows * (256 * 4 + 8 * 3 * 4 + 8)
        print(
            f"\n{a.n:,} trajectories, Fourier keys (256-d), shards of {a.shard_rows:,} rows "
            f"({shard_bytes / 1e6:.1f} MB each), 64 queries, k = 300"
        )
        table = print_table(
            rows,
            [
                "setup",
                "workers",
                "build_s",
                "build_rows_per_s",
                "search_ms",
                "queries_per_s",
                "identical",
                "reduced_ms",
                "reduced_recall",
            ],
        )
        payload = {"n": a.n, "shard_rows": a.shard_rows, "rows": rows, "table": table}
        write_json("bench_sharded", payload, a.out)
        return payload
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
