"""``trajmem bench``: recall, latency and bytes of each index on a saved memory."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..index.base import IVFParams
from .common import to_json


def _default_bench_indexes() -> list[str]:
    specs = ["flat"]
    try:
        import sklearn  # noqa: F401  (the reduced index's PCA)

        specs.append("reduced")
    except ImportError:
        pass
    try:
        import faiss  # noqa: F401

        specs += ["faiss:HNSW32", "faiss:IVF256,Flat", "faiss:SQ8"]
    except ImportError:
        pass
    try:
        import torch  # noqa: F401

        specs += ["torch", "torch:bfloat16"]
    except ImportError:
        pass
    return specs


def cmd_bench(args: Any) -> int:
    from ..index.bench import bench_indexes, holdout_queries
    from ..memory import TrajectoryMemory

    mem = TrajectoryMemory.load(args.memory)
    specs = args.index or _default_bench_indexes()
    if args.query_latents:
        q = np.load(args.query_latents, allow_pickle=False)
        q = mem.query_keys(q, unchecked=True)
        excl = None
    else:
        q, excl = holdout_queries(mem, args.n_queries, seed=args.seed)
    k = min(args.k, len(mem) - (0 if excl is None else 1))
    build: dict[str, dict] = {"reduced": {"k": k}, "torch:reduced": {"k": k}}
    names = list(specs)
    for spec in names:
        if spec != "flat" and spec not in mem.indexes:
            mem.add_index(spec, directory=True if args.save_indexes else None, **build.get(spec, {}))
    saved = str(args.memory) + ".indexes" if args.save_indexes else None
    params = {s: IVFParams(nprobe=args.nprobe) for s in names if s.startswith("faiss:IVF")}
    reports = bench_indexes(
        mem, names, q, k, exclude_ids=excl, batches=tuple(args.batch), repeat=args.repeat, params=params
    )
    if args.json:
        print(to_json({"indexes": [r.as_dict() for r in reports], "index_files": saved}, indent=2))
        return 0
    what = "held-out memory rows" if excl is not None else "queries"
    print(f"{len(q)} {what}, k = {k}, memory of {len(mem):,}")
    head = ["index", f"recall@{k}", "identical", *[f"ms@{b}" for b in args.batch], "MB"]
    print("  ".join(f"{h:>14}" for h in head))
    for r in reports:
        cells = [
            r.index,
            f"{r.recall:.4f}",
            f"{r.identical:.3f}",
            *[f"{r.latency_ms[b]:.2f}" for b in args.batch],
        ]
        cells.append(f"{r.index_bytes / 1e6:.1f}")
        print("  ".join(f"{c:>14}" for c in cells))
    if saved:
        print(f"index files: {saved}/")
    return 0


def register(sub: Any) -> None:
    bn = sub.add_parser("bench", help="recall, latency and bytes of each index on a saved memory")
    bn.add_argument("memory", help="a memory file (.h5, .hdf5) or store (.zarr)")
    bn.add_argument(
        "--index",
        action="append",
        default=None,
        help="an index to measure (repeat): flat, reduced, torch, torch:bfloat16, faiss:<factory>; "
        "default: all that the installed extras allow",
    )
    bn.add_argument(
        "--query-latents",
        default=None,
        help="(Q, T, D) or (Q, T*D) .npy query latents; default: held-out memory rows that exclude "
        "themselves",
    )
    bn.add_argument("--n-queries", type=int, default=64, help="held-out memory rows used as queries")
    bn.add_argument("--k", type=int, default=300, help="neighbours per query")
    bn.add_argument(
        "--batch",
        type=int,
        action="append",
        default=None,
        help="query batch sizes to time (repeat; 1 and 64)",
    )
    bn.add_argument("--repeat", type=int, default=3, help="timed repetitions (the median counts)")
    bn.add_argument("--nprobe", type=int, default=16, help="IVF lists probed")
    bn.add_argument(
        "--save-indexes",
        action="store_true",
        help="write the built indexes beside the memory (MEMORY.indexes/) for the next run",
    )
    bn.add_argument("--seed", type=int, default=42, help="seed of the held-out rows")
    bn.set_defaults(func=cmd_bench)
