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


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=None, help="use only the first ROWS memory rows")
    ap.add_argument("--queries", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-slow", action="store_true", help="skip HNSW and IVF (their builds take minutes)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import faiss
    import torch

    threads = torch.get_num_threads()
    _set_threads(threads)
    pm = load_paper_memory()
    n = len(pm.keys) if args.rows is None else min(args.rows, len(pm.keys))
    t0 = time.perf_counter()
    mem = trajmem.TrajectoryMemory.from_keys(pm.keys[:n], pm.trajectories[:n], fingerprint=pm.fingerprint)
    load_s = time.perf_counter() - t0
    keys = mem.keys
    d = keys.shape[1]
    q = pm.query_keys[: args.queries]
    qs = {b: q[np.arange(b) % len(q)] for b in BATCHES}
    print(
        f"memory {n:,} x {d:,} ({keys.nbytes / 1e9:.2f} GB, loaded in {load_s:.1f} s); {len(q)} queries",
        flush=True,
    )

    exact = mem.search(q, K, unchecked=True)
    rows: list[dict] = []

    def timed(fn, b):
        return 1e3 * median_time(lambda: fn(qs[b]), repeat=args.repeat if b > 1 else 2 * args.repeat)

    def record(name, search_fn, *, build_s, scan_bytes, touched, rerank, note=""):
        res_ids, res_scores = search_fn(q)
        same = np.mean(
            [
                np.array_equal(a, b) and np.array_equal(c, e)
                for a, b, c, e in zip(res_ids, exact.ids, res_scores, exact.scores)
            ]
        )
        row = {
            "index": name,
            "recall@300": recall_at_k(res_ids, exact.ids),
            "identical": float(same),
            **{f"ms@{b}": timed(search_fn, b) for b in BATCHES},
            "build_s": build_s,
            "scan_MB": scan_bytes / 1e6,
            "touched_MB": touched / 1e6,
            "rerank_MB": rerank / 1e6,
            "note": note,
        }
        rows.append(row)
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)

    def via_mem(index, params=None):
        def fn(qq):
            r = mem.search(qq, K, unchecked=True, index=index, params=params)
            return r.ids, r.scores

        return fn

    # the peer: FAISS's exact search
    def faiss_knn(qq):
        s, i = faiss.knn(qq, keys, K, metric=faiss.METRIC_INNER_PRODUCT)
        return i, s

    record("faiss.knn (peer)", faiss_knn, build_s=0.0, scan_bytes=keys.nbytes, touched=keys.nbytes, rerank=0)
    record(
        "flat float32",
        via_mem("flat"),
        build_s=0.0,
        scan_bytes=keys.nbytes,
        touched=keys.nbytes,
        rerank=0,
        note="exact, canonical",
    )

    t0 = time.perf_counter()
    tune_q = pm.query_keys[args.queries :] if len(pm.query_keys) > args.queries + 32 else None
    red = mem.add_index("reduced", target_recall=0.999, k=K, queries=tune_q, directory=False)
    red_s = time.perf_counter() - t0
    dim, alpha = red.z.shape[1], red.alpha
    record(
        "reduced",
        via_mem("reduced"),
        build_s=red_s,
        scan_bytes=red.nbytes,
        touched=n * dim * 4,
        rerank=int(np.ceil(alpha * K)) * d * 4,
        note=f"dim {dim}, alpha {alpha:.2f} (tuned)",
    )

    t0 = time.perf_counter()
    mem.add_index("torch", name="torch32")
    record(
        "torch float32",
        via_mem("torch32"),
        build_s=time.perf_counter() - t0,
        scan_bytes=keys.nbytes,
        touched=keys.nbytes,
        rerank=0,
        note="exact, canonical",
    )
    mem.drop_index("torch32")
    t0 = time.perf_counter()
    bf = mem.add_index("torch:bfloat16", name="torch-bf16")
    record(
        "torch bf16",
        via_mem("torch-bf16"),
        build_s=time.perf_counter() - t0,
        scan_bytes=bf.nbytes,
        touched=bf.nbytes,
        rerank=int(np.ceil(bf.alpha * K)) * d * 4,
        note=f"alpha {bf.alpha}, canonical re-score",
    )
    tb_rows = {}
    for b in (64, 256):
        tb_rows[b] = 1e3 * median_time(
            lambda b=b: mem.search(torch.from_numpy(qs[b]), K, unchecked=True, index="torch-bf16"),
            repeat=args.repeat,
        )
    bf = None
    mem.drop_index("torch-bf16")
    gc.collect()
    t0 = time.perf_counter()
    bp = mem.add_index("torch:bfloat16-pca", name="torch-bf16-proj", dim=BF16_DIM)
    record(
        f"torch bf16 dim {BF16_DIM}",
        via_mem("torch-bf16-proj"),
        build_s=time.perf_counter() - t0,
        scan_bytes=bp.nbytes,
        touched=bp.nbytes,
        rerank=int(np.ceil(bp.alpha * K)) * d * 4,
        note="principal basis + residual bound, canonical re-score",
    )
    bp = None
    mem.drop_index("torch-bf16-proj")
    gc.collect()

    # FAISS's own PCA128 + IndexRefineFlat: k_factor swept to the reduced index's recall
    t0 = time.perf_counter()
    pca = faiss.index_factory(d, "PCA128,Flat", faiss.METRIC_INNER_PRODUCT)
    rng = np.random.default_rng(42)
    # FAISS's PCAMatrix eigendecomposes the n×n Gram matrix when n < d: 4,096 rows keep it to seconds
    pca.train(np.ascontiguousarray(keys[np.sort(rng.choice(n, size=min(n, 4096), replace=False))]))
    refine = faiss.IndexRefineFlat(pca)
    refine.add(keys)
    pca_s = time.perf_counter() - t0
    red_recall = [r for r in rows if r["index"] == "reduced"][0]["recall@300"]
    for kf in (1, 2, 4, 8, 16, 32):
        params = faiss.IndexRefineSearchParameters(k_factor=kf)
        s, i = refine.search(q, K, params=params)
        rec = recall_at_k(i, exact.ids)
        print(f"PCA128,Flat+RFlat k_factor {kf}: recall {rec:.4f}")
        if rec >= red_recall or kf == 32:
            break

    def faiss_pca(qq, params=params, refine=refine):
        s, i = refine.search(qq, K, params=params)
        return i, s

    record(
        "FAISS PCA128,Flat+RFlat (peer)",
        faiss_pca,
        build_s=pca_s,
        scan_bytes=n * 128 * 4 + 128 * d * 4,
        touched=n * 128 * 4,
        rerank=kf * K * d * 4,
        note=f"k_factor {kf}",
    )
    refine = pca = faiss_pca = None
    gc.collect()

    specs = [("SQ8", {}, None)]
    if not args.skip_slow:
        specs += [("IVF1024,Flat", {"train_rows": 40_000}, {"nprobe": 64}), ("HNSW32", {}, None)]
    for factory, build, params in specs:
        t0 = time.perf_counter()
        fi = mem.add_index(f"faiss:{factory}", directory=False, **build)
        bs = time.perf_counter() - t0
        if factory.startswith("IVF"):
            touched = int(n * d * 4 * params["nprobe"] / 1024)
        elif factory == "SQ8":
            touched = n * d
        else:
            faiss.cvar.hnsw_stats.reset()
            fi.shortlists(q[:16], K)
            touched = int(faiss.cvar.hnsw_stats.ndis / 16 * d * 4)
        record(
            f"faiss:{factory}",
            via_mem(f"faiss:{factory}", params),
            build_s=bs,
            scan_bytes=fi.nbytes,
            touched=touched,
            rerank=2 * K * d * 4,
            note=f"alpha 2{', ' + str(params) if params else ''}",
        )
        mem.drop_index(f"faiss:{factory}")
        del fi
        gc.collect()

    by = {r["index"]: r for r in rows}
    knn = by["faiss.knn (peer)"]
    proj = by[f"torch bf16 dim {BF16_DIM}"]
    targets = {
        "reduced recall@300 >= 0.999": by["reduced"]["recall@300"] >= 0.999,
        "reduced >= 20x flat at batch 1": by["flat float32"]["ms@1"] / by["reduced"]["ms@1"] >= 20,
        "reduced faster than FAISS PCA128+refine at batch 1": by["reduced"]["ms@1"]
        < by["FAISS PCA128,Flat+RFlat (peer)"]["ms@1"],
        "reduced scan structure >= 30x smaller than keys": keys.nbytes / by["reduced"]["scan_MB"] / 1e6 >= 30,
        "torch bf16 >= 2x faiss.knn at batch 64": knn["ms@64"] / by["torch bf16"]["ms@64"] >= 2,
        "torch bf16 >= 2.5x faiss.knn at batch 256": knn["ms@256"] / by["torch bf16"]["ms@256"] >= 2.5,
        "torch bf16 top-300 identical to exact": by["torch bf16"]["identical"] == 1.0,
        f"torch bf16 dim {BF16_DIM} >= 2.5x faiss.knn at batch 256": knn["ms@256"] / proj["ms@256"] >= 2.5,
        f"torch bf16 dim {BF16_DIM} top-300 identical to exact": proj["identical"] == 1.0,
    }
    ratios = {
        "flat/reduced @1": by["flat float32"]["ms@1"] / by["reduced"]["ms@1"],
        "faiss.knn/torch bf16 @64": knn["ms@64"] / by["torch bf16"]["ms@64"],
        "faiss.knn/torch bf16 @256": knn["ms@256"] / by["torch bf16"]["ms@256"],
        "faiss.knn/torch bf16 tensors @64": knn["ms@64"] / tb_rows[64],
        "faiss.knn/torch bf16 tensors @256": knn["ms@256"] / tb_rows[256],
        f"faiss.knn/torch bf16 dim {BF16_DIM} @64": knn["ms@64"] / proj["ms@64"],
        f"faiss.knn/torch bf16 dim {BF16_DIM} @256": knn["ms@256"] / proj["ms@256"],
        "keys/reduced scan bytes": keys.nbytes / (by["reduced"]["scan_MB"] * 1e6),
    }
    cols = [
        "index",
        "recall@300",
        "identical",
        *[f"ms@{b}" for b in BATCHES],
        "build_s",
        "scan_MB",
        "touched_MB",
        "rerank_MB",
        "note",
    ]
    print(f"\nPaper-scale memory: {n:,} keys x {d:,}, k = {K}, {len(q)} held-out queries, {threads} threads")
    table = print_table(rows, cols)
    print("\nRatios (same run): " + ", ".join(f"{k} = {v:.2f}" for k, v in ratios.items()))
    for k, v in targets.items():
        print(f"  [{'met' if v else 'MISSED'}] {k}")
    payload = {
        "n": n,
        "dim": d,
        "k": K,
        "queries": len(q),
        "threads": threads,
        "encoder": {
            "fingerprint": pm.fingerprint,
            **{k: pm.encoder_info.get(k) for k in ("seconds", "steps", "best_val_ade")},
        },
        "rows": rows,
        "ratios": ratios,
        "targets": targets,
        "reduced_tuning": list(red.tuning),
        "table": table,
    }
    write_json("bench_indexes", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
