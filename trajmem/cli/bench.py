"""``trajmem bench``: recall, latency and bytes of each index on a saved memory."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from ..index.base import IVFParams


def _default_bench_indexes() -> list[str]:
    specs = ["flat", "reduced"]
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
    if args.queries:
        q = np.load(args.queries, allow_pickle=False)
        q = mem.query_keys(q, unchecked=True)
        excl = None
    else:
        q, excl = holdout_queries(mem, args.n_queries, seed=args.seed)
    k = min(args.k, len(mem) - (0 if excl is None else 1))
    build: dict[str, dict] = {"reduced": {"k": k}, "torch:reduced": {"k": k}}
    names = list(specs)
    for spec in names:
        if spec != "flat" and spec not in mem.indexes:
            mem.add_index(spec, directory=None if not args.no_save else False, **build.get(spec, {}))
    params = {s: IVFParams(nprobe=args.nprobe) for s in names if s.startswith("faiss:IVF")}
    reports = bench_indexes(
        mem, names, q, k, exclude_ids=excl, batches=tuple(args.batch), repeat=args.repeat, params=params
    )
    if args.json:
        print(json.dumps([r.as_dict() for r in reports], indent=2))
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
        "--queries",
        default=None,
        help="(Q, T, D) or (Q, T*D) .npy query latents; default: "
        "held-out memory rows that exclude themselves",
    )
    bn.add_argument("--n-queries", type=int, default=64)
    bn.add_argument("--k", type=int, default=300)
    bn.add_argument("--batch", type=int, action="append", default=None)
    bn.add_argument("--repeat", type=int, default=3)
    bn.add_argument("--nprobe", type=int, default=16)
    bn.add_argument("--no-save", action="store_true", help="do not save built indexes beside the memory")
    bn.add_argument("--seed", type=int, default=42)
    bn.add_argument("--json", action="store_true")
    bn.set_defaults(func=cmd_bench)
