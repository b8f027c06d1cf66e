"""Every index spec in RAM against ``faiss.knn`` at batch 1 and 64, timed in turns, on the keys
of the beyond-RAM benchmark (1,000,000 × 2,048 structured float32 keys, 8.2 GB) held in RAM.

    python benchmarks/bench_inram.py                    # 1,000,000 x 2,048, k = 300
    python benchmarks/bench_inram.py --rows 200000      # a quicker look

The keys (a smooth function of 16 numbers, as trajectory keys are) are made once by
``bench_beyond_ram.make`` in ``--dir`` and loaded into RAM. Each index is timed in turns with
``faiss.knn`` (``--turns`` turns of one call each after a warm-up; a shared machine's memory
bandwidth drifts by tens of percent within minutes): ``speed_vs_faiss`` is ``faiss.knn``'s
median time over the index's (above 1: faster than FAISS), ``worst_turn`` the lowest single
turn's ratio. ``recall`` is recall@k against exact search, ``identical`` the share of queries
whose top-k ids and scores equal exact search. The CPU's instruction sets and BLAS are recorded
(AVX2-only and AVX-512 machines differ). Writes ``benchmarks/results/bench_inram.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path
from bench_beyond_ram import make, numpy_topk

import trajmem
from trajmem.index.cpu import summary

#: (row name, index spec, build parameters); None: the memory's built-in exact search
SPECS: list[tuple[str, str | None, dict]] = [
    ("trajmem flat (exact)", None, {}),
    ("torch", "torch", {}),
    ("torch:bfloat16", "torch:bfloat16", {}),
    ("torch:bfloat16-pca (dim 256)", "torch:bfloat16-pca", {"dim": 256}),
    ("reduced (dim 128, alpha 4)", "reduced", {"dim": 128, "alpha": 4.0}),
    ("reduced (tuned: recall@300 0.999 on held-out rows)", "reduced", {}),
    ("torch:reduced (dim 128, alpha 4)", "torch:reduced", {"dim": 128, "alpha": 4.0}),
]


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=2048)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--turns", type=int, default=3)
    ap.add_argument("--dir", default="/tmp/trajmem-beyond-ram", help="where the keys are made once")
    ap.add_argument("--specs", default=None, help="comma-separated row names' specs to run (default: all)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import faiss

    d = Path(a.dir)
    make(d, a.rows, a.dim)
    keys = np.load(d / "keys.npy")  # into RAM
    keys.setflags(write=False)  # read-only unit keys: the memory keeps them as they are, no copy
    qs = np.load(d / "queries.npy").astype(np.float32)
    traj = np.zeros((len(keys), 8, 3), np.float32)  # geometry does not matter for speed
    mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint="bench:inram", latent_shape=(1, a.dim))
    k = a.k
    exact = {b: mem.search(qs[:b], k, fingerprint="bench:inram") for b in (1, 64)}
    chosen = None if a.specs is None else set(a.specs.split(","))
    rows: list[dict] = []
    t_numpy = _time(lambda: numpy_topk(keys, qs[:64], k))
    rows.append({"index": "numpy matmul + argpartition (peer)", "batch": 64, "ms": 1e3 * t_numpy})
    for name, spec, params in SPECS:
        if chosen is not None and (spec or "flat") not in chosen:
            continue
        t0 = time.perf_counter()
        if spec is not None:
            mem.add_index(spec, **params)
        build_s = time.perf_counter() - t0
        for b in (1, 64):
            q = qs[:b]

            def ours(q=q):
                return mem.search(q, k, index=spec or "flat", fingerprint="bench:inram")

            def peer(q=q):
                return faiss.knn(q, keys, k, metric=faiss.METRIC_INNER_PRODUCT)

            res = ours()
            peer()
            t_ours, t_peer = [], []
            for _ in range(a.turns):
                t_peer.append(_time(peer))
                t_ours.append(_time(ours))
            ref = exact[b]
            recall = np.mean([len(np.intersect1d(x, y)) / k for x, y in zip(res.ids, ref.ids)])
            same = np.mean(
                [
                    np.array_equal(x, y) and np.array_equal(s, t)
                    for x, y, s, t in zip(res.ids, ref.ids, res.scores, ref.scores)
                ]
            )
            rows.append(
                {
                    "index": name,
                    "batch": b,
                    "ms": 1e3 * float(np.median(t_ours)),
                    "faiss_ms": 1e3 * float(np.median(t_peer)),
                    "speed_vs_faiss": float(np.median(t_peer) / np.median(t_ours)),
                    "worst_turn": float(min(p / o for p, o in zip(t_peer, t_ours))),
                    "recall": float(recall),
                    "identical": float(same),
                    "build_s": build_s,
                    "note": repr(mem.index(spec)) if spec else "exact, canonical",
                }
            )
            print(f"{name} b{b}: {rows[-1]['ms']:.0f} ms, faiss {rows[-1]['faiss_ms']:.0f} ms", flush=True)
        if spec is not None:
            mem.drop_index(spec)
    cpu = summary()
    print(f"\nN = {len(keys):,}, d = {a.dim:,}, k = {k}; CPU: {cpu}\n")
    print_table(
        rows,
        [
            "index",
            "batch",
            "ms",
            "faiss_ms",
            "speed_vs_faiss",
            "worst_turn",
            "recall",
            "identical",
            "build_s",
        ],
    )
    payload = {"rows": len(keys), "dim": a.dim, "k": k, "turns": a.turns, "cpu": cpu, "results": rows}
    write_json("bench_inram", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
