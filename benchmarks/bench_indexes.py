"""Indexes at paper scale: recall@300 against exact search, median latency at batches 1, 64 and
256, build time, resident bytes of the scan structure and bytes touched per query, for
trajmem's flat, reduced, torch float32 and torch bf16 indexes (all dimensions, and a 1,024-d
basis), trajmem's FAISS backends (HNSW32, IVF1024,Flat, SQ8) and FAISS's own ``PCA128,Flat``
+ ``IndexRefineFlat``; the peer ``faiss.knn`` runs in the same process for the ratios.

    python benchmarks/paper_memory.py      # once: trains/encodes the cached paper-scale memory
    python benchmarks/bench_indexes.py     # ~15 min on 2 cores
    python benchmarks/bench_indexes.py --rows 20000 --skip-slow   # a quick look

The memory and queries are those of ``benchmarks/paper_memory.py`` (110,335 keys of 8,192
dimensions from the trained paper-width Stage-1 encoder; held-out real windows with 0.10 m of
waypoint noise as oracle queries). The reduced index chooses its dimension and α for recall@300
>= 0.999 on the held-out queries that the timings do not use. Bytes touched per query count
the scan and the canonical re-score (``rerank``) separately. Writes benchmarks/results/bench_indexes.json.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np
from _common import median_time, print_table, write_json  # the script folder is on sys.path
from paper_memory import load as load_paper_memory  # noqa: E402

import trajmem  # noqa: E402
from trajmem.index.bench import recall_at_k  # noqa: E402

K = 300
BATCHES = (1, 64, 256)
BF16_DIM = 1024  # the projected bf16 index: coordinates in a 1,024-d principal basis


def _set_threads(n: int) -> None:
    import faiss
    from threadpoolctl import threadpool_limits

    faiss.omp_set_num_threads(n)
    threadpool_limits(n)


class Bench:
    """One run's memory, queries, exact answer and rows: :meth:`record` times a search function
    (``queries -> (ids, scores)``) at every batch and compares it with the exact answer."""

    def __init__(self, mem: trajmem.TrajectoryMemory, q: np.ndarray, repeat: int) -> None:
        self.mem, self.q, self.repeat = mem, q, repeat
        self.keys = mem.keys
        self.n, self.d = self.keys.shape
        self.qs = {b: q[np.arange(b) % len(q)] for b in BATCHES}
        self.exact = mem.search(q, K, unchecked=True)
        self.rows: list[dict] = []

    def timed(self, fn, b: int) -> float:
        return 1e3 * median_time(lambda: fn(self.qs[b]), repeat=self.repeat if b > 1 else 2 * self.repeat)

    def record(self, name, search_fn, *, build_s, scan_bytes, touched, rerank, note="") -> dict:
        res_ids, res_scores = search_fn(self.q)
        ex = self.exact
        same = np.mean(
            [
                np.array_equal(a, b) and np.array_equal(c, e)
                for a, b, c, e in zip(res_ids, ex.ids, res_scores, ex.scores)
            ]
        )
        row = {
            "index": name,
            "recall@300": recall_at_k(res_ids, ex.ids),
            "identical": float(same),
            **{f"ms@{b}": self.timed(search_fn, b) for b in BATCHES},
            "build_s": build_s,
            "scan_MB": scan_bytes / 1e6,
            "touched_MB": touched / 1e6,
            "rerank_MB": rerank / 1e6,
            "note": note,
        }
        self.rows.append(row)
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
        return row

    def via_mem(self, index, params=None):
        def fn(qq):
            r = self.mem.search(qq, K, unchecked=True, index=index, params=params)
            return r.ids, r.scores

        return fn

    def by(self) -> dict[str, dict]:
        return {r["index"]: r for r in self.rows}


def bench_exact(b: Bench) -> None:
    """The peer ``faiss.knn`` and the flat index."""
    import faiss

    def faiss_knn(qq):
        s, i = faiss.knn(qq, b.keys, K, metric=faiss.METRIC_INNER_PRODUCT)
        return i, s

    nb = b.keys.nbytes
    b.record("faiss.knn (peer)", faiss_knn, build_s=0.0, scan_bytes=nb, touched=nb, rerank=0)
    b.record(
        "flat float32",
        b.via_mem("flat"),
        build_s=0.0,
        scan_bytes=nb,
        touched=nb,
        rerank=0,
        note="exact, canonical",
    )


def bench_reduced(b: Bench, tune_q: np.ndarray | None) -> object:
    """The reduced index, its dimension and α tuned for recall@300 >= 0.999 on ``tune_q``."""
    t0 = time.perf_counter()
    red = b.mem.add_index("reduced", target_recall=0.999, k=K, queries=tune_q, directory=False)
    red_s = time.perf_counter() - t0
    dim, alpha = red.z.shape[1], red.alpha
    b.record(
        "reduced",
        b.via_mem("reduced"),
        build_s=red_s,
        scan_bytes=red.nbytes,
        touched=b.n * dim * 4,
        rerank=int(np.ceil(alpha * K)) * b.d * 4,
        note=f"dim {dim}, alpha {alpha:.2f} (tuned)",
    )
    return red


def bench_torch(b: Bench) -> dict[int, float]:
    """The torch float32 and bf16 indexes (all dimensions, and a ``BF16_DIM`` principal basis);
    returns the bf16 index's ms per batch of 64 and 256 with tensor queries."""
    import torch

    t0 = time.perf_counter()
    b.mem.add_index("torch", name="torch32")
    nb = b.keys.nbytes
    b.record(
        "torch float32",
        b.via_mem("torch32"),
        build_s=time.perf_counter() - t0,
        scan_bytes=nb,
        touched=nb,
        rerank=0,
        note="exact, canonical",
    )
    b.mem.drop_index("torch32")
    t0 = time.perf_counter()
    bf = b.mem.add_index("torch:bfloat16", name="torch-bf16")
    b.record(
        "torch bf16",
        b.via_mem("torch-bf16"),
        build_s=time.perf_counter() - t0,
        scan_bytes=bf.nbytes,
        touched=bf.nbytes,
        rerank=int(np.ceil(bf.alpha * K)) * b.d * 4,
        note=f"alpha {bf.alpha}, canonical re-score",
    )
    tensors = {}
    for batch in (64, 256):
        tensors[batch] = 1e3 * median_time(
            lambda batch=batch: b.mem.search(
                torch.from_numpy(b.qs[batch]), K, unchecked=True, index="torch-bf16"
            ),
            repeat=b.repeat,
        )
    bf = None
    b.mem.drop_index("torch-bf16")
    gc.collect()
    t0 = time.perf_counter()
    bp = b.mem.add_index("torch:bfloat16-pca", name="torch-bf16-proj", dim=BF16_DIM)
    b.record(
        f"torch bf16 dim {BF16_DIM}",
        b.via_mem("torch-bf16-proj"),
        build_s=time.perf_counter() - t0,
        scan_bytes=bp.nbytes,
        touched=bp.nbytes,
        rerank=int(np.ceil(bp.alpha * K)) * b.d * 4,
        note="principal basis + residual bound, canonical re-score",
    )
    bp = None
    b.mem.drop_index("torch-bf16-proj")
    gc.collect()
    return tensors


def bench_faiss_pca_refine(b: Bench) -> None:
    """FAISS's own ``PCA128,Flat`` + ``IndexRefineFlat``, ``k_factor`` swept up to the reduced
    index's recall."""
    import faiss

    t0 = time.perf_counter()
    pca = faiss.index_factory(b.d, "PCA128,Flat", faiss.METRIC_INNER_PRODUCT)
    rng = np.random.default_rng(42)
    # FAISS's PCAMatrix eigendecomposes the n×n Gram matrix when n < d: 4,096 rows keep it to seconds
    pca.train(np.ascontiguousarray(b.keys[np.sort(rng.choice(b.n, size=min(b.n, 4096), replace=False))]))
    refine = faiss.IndexRefineFlat(pca)
    refine.add(b.keys)
    pca_s = time.perf_counter() - t0
    red_recall = b.by()["reduced"]["recall@300"]
    for kf in (1, 2, 4, 8, 16, 32):
        params = faiss.IndexRefineSearchParameters(k_factor=kf)
        s, i = refine.search(b.q, K, params=params)
        rec = recall_at_k(i, b.exact.ids)
        print(f"PCA128,Flat+RFlat k_factor {kf}: recall {rec:.4f}")
        if rec >= red_recall or kf == 32:
            break

    def faiss_pca(qq, params=params, refine=refine):
        s, i = refine.search(qq, K, params=params)
        return i, s

    b.record(
        "FAISS PCA128,Flat+RFlat (peer)",
        faiss_pca,
        build_s=pca_s,
        scan_bytes=b.n * 128 * 4 + 128 * b.d * 4,
        touched=b.n * 128 * 4,
        rerank=kf * K * b.d * 4,
        note=f"k_factor {kf}",
    )
    refine = pca = faiss_pca = None
    gc.collect()


def bench_faiss_backends(b: Bench, slow: bool) -> None:
    """trajmem's FAISS backends: SQ8, and with ``slow`` IVF1024,Flat (nprobe 64) and HNSW32."""
    import faiss

    specs = [("SQ8", {}, None)]
    if slow:
        specs += [("IVF1024,Flat", {"train_rows": 40_000}, {"nprobe": 64}), ("HNSW32", {}, None)]
    n, d = b.n, b.d
    for factory, build, params in specs:
        t0 = time.perf_counter()
        fi = b.mem.add_index(f"faiss:{factory}", directory=False, **build)
        bs = time.perf_counter() - t0
        if factory.startswith("IVF"):
            touched = int(n * d * 4 * params["nprobe"] / 1024)
        elif factory == "SQ8":
            touched = n * d
        else:
            faiss.cvar.hnsw_stats.reset()
            fi.shortlists(b.q[:16], K)
            touched = int(faiss.cvar.hnsw_stats.ndis / 16 * d * 4)
        b.record(
            f"faiss:{factory}",
            b.via_mem(f"faiss:{factory}", params),
            build_s=bs,
            scan_bytes=fi.nbytes,
            touched=touched,
            rerank=2 * K * d * 4,
            note=f"alpha 2{', ' + str(params) if params else ''}",
        )
        b.mem.drop_index(f"faiss:{factory}")
        del fi
        gc.collect()


def targets_and_ratios(b: Bench, tensors: dict[int, float]) -> tuple[dict[str, bool], dict[str, float]]:
    """The issue's targets (met or missed) and the ratios to the peers, from one run's rows."""
    by = b.by()
    knn, red, flat = by["faiss.knn (peer)"], by["reduced"], by["flat float32"]
    bf, proj = by["torch bf16"], by[f"torch bf16 dim {BF16_DIM}"]
    targets = {
        "reduced recall@300 >= 0.999": red["recall@300"] >= 0.999,
        "reduced >= 20x flat at batch 1": flat["ms@1"] / red["ms@1"] >= 20,
        "reduced faster than FAISS PCA128+refine at batch 1": red["ms@1"]
        < by["FAISS PCA128,Flat+RFlat (peer)"]["ms@1"],
        "reduced scan structure >= 30x smaller than keys": b.keys.nbytes / red["scan_MB"] / 1e6 >= 30,
        "torch bf16 >= 2x faiss.knn at batch 64": knn["ms@64"] / bf["ms@64"] >= 2,
        "torch bf16 >= 2.5x faiss.knn at batch 256": knn["ms@256"] / bf["ms@256"] >= 2.5,
        "torch bf16 top-300 identical to exact": bf["identical"] == 1.0,
        f"torch bf16 dim {BF16_DIM} >= 2.5x faiss.knn at batch 256": knn["ms@256"] / proj["ms@256"] >= 2.5,
        f"torch bf16 dim {BF16_DIM} top-300 identical to exact": proj["identical"] == 1.0,
    }
    ratios = {
        "flat/reduced @1": flat["ms@1"] / red["ms@1"],
        "faiss.knn/torch bf16 @64": knn["ms@64"] / bf["ms@64"],
        "faiss.knn/torch bf16 @256": knn["ms@256"] / bf["ms@256"],
        "faiss.knn/torch bf16 tensors @64": knn["ms@64"] / tensors[64],
        "faiss.knn/torch bf16 tensors @256": knn["ms@256"] / tensors[256],
        f"faiss.knn/torch bf16 dim {BF16_DIM} @64": knn["ms@64"] / proj["ms@64"],
        f"faiss.knn/torch bf16 dim {BF16_DIM} @256": knn["ms@256"] / proj["ms@256"],
        "keys/reduced scan bytes": b.keys.nbytes / (red["scan_MB"] * 1e6),
    }
    return targets, ratios


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=None, help="use only the first ROWS memory rows")
    ap.add_argument("--queries", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-slow", action="store_true", help="skip HNSW and IVF (their builds take minutes)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import torch

    threads = torch.get_num_threads()
    _set_threads(threads)
    pm = load_paper_memory()
    n = len(pm.keys) if args.rows is None else min(args.rows, len(pm.keys))
    t0 = time.perf_counter()
    mem = trajmem.TrajectoryMemory.from_keys(pm.keys[:n], pm.trajectories[:n], fingerprint=pm.fingerprint)
    load_s = time.perf_counter() - t0
    b = Bench(mem, pm.query_keys[: args.queries], args.repeat)
    print(
        f"memory {n:,} x {b.d:,} ({b.keys.nbytes / 1e9:.2f} GB, loaded in {load_s:.1f} s); "
        f"{len(b.q)} queries",
        flush=True,
    )
    bench_exact(b)
    tune_q = pm.query_keys[args.queries :] if len(pm.query_keys) > args.queries + 32 else None
    red = bench_reduced(b, tune_q)
    tensors = bench_torch(b)
    bench_faiss_pca_refine(b)
    bench_faiss_backends(b, slow=not args.skip_slow)
    targets, ratios = targets_and_ratios(b, tensors)
    cols = [
        "index",
        "recall@300",
        "identical",
        *[f"ms@{x}" for x in BATCHES],
        "build_s",
        "scan_MB",
        "touched_MB",
        "rerank_MB",
        "note",
    ]
    print(
        f"\nPaper-scale memory: {n:,} keys x {b.d:,}, k = {K}, {len(b.q)} held-out queries, {threads} threads"
    )
    table = print_table(b.rows, cols)
    print("\nRatios (same run): " + ", ".join(f"{k} = {v:.2f}" for k, v in ratios.items()))
    for k, v in targets.items():
        print(f"  [{'met' if v else 'MISSED'}] {k}")
    payload = {
        "n": n,
        "dim": b.d,
        "k": K,
        "queries": len(b.q),
        "threads": threads,
        "encoder": {
            "fingerprint": pm.fingerprint,
            **{k: pm.encoder_info.get(k) for k in ("seconds", "steps", "best_val_ade")},
        },
        "rows": b.rows,
        "ratios": ratios,
        "targets": targets,
        "reduced_tuning": list(red.tuning),
        "table": table,
    }
    write_json("bench_indexes", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
