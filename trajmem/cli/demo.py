"""``trajmem demo``: build a memory, query it with held-out scenes, print and plot what the
candidate sets reach (generated trajectories by default)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..encoders import NAMES as ENCODERS
from ..encoders import by_name
from .common import to_json


def _demo_scenes(args):
    """(memory trajectories, memory metadata, query scenes, description)."""
    if args.data is None:
        from .. import synth

        mem = synth.generate(args.n, seed=args.seed)
        queries = synth.generate(args.n_queries, seed=args.seed + 1)  # held out: another seed
        return (
            mem.future,
            {"scenario": mem.scenario, "log": mem.log},
            queries,
            (
                f"trajmem.synth: {args.n:,} generated memory trajectories (seed {args.seed}), "
                f"{args.n_queries:,} held-out queries (seed {args.seed + 1})"
            ),
        )
    from ..data import load_windows, split_by_log

    w = load_windows(args.data)
    train, test = split_by_log(w.log_keys, groups=w.source, seed=args.seed)
    mem_w, q_w = w.subset(train), w.subset(test)
    if args.n_queries < len(q_w):
        pick = np.random.default_rng(args.seed).choice(len(q_w), args.n_queries, replace=False)
        q_w = q_w.subset(np.sort(pick))
    return (
        mem_w.future,
        mem_w.metadata(),
        q_w,
        (
            f"{args.data}: {len(mem_w):,} memory windows from {len(set(mem_w.log_keys)):,} logs, "
            f"{len(q_w):,} queries from {len(set(q_w.log_keys)):,} held-out logs"
        ),
    )


def cmd_demo(args: Any) -> int:
    from .._optional import require
    from ..memory import TrajectoryMemory
    from ..plots import plot_bev_panels, plot_min_ade_vs_k

    require("matplotlib", "plots", "trajmem demo (it draws its results)")  # said before any work
    from ..producers import ConstantVelocityProducer, OracleProducer
    from ..stats import candidate_stats

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    traj, meta, scenes, what = _demo_scenes(args)
    encoder = by_name(args.encoder)
    t0 = time.perf_counter()
    mem = TrajectoryMemory.build(traj, encoder, metadata=meta, progress=not args.quiet)
    t_build = time.perf_counter() - t0
    k = min(args.k, len(mem))
    ks = [x for x in (1, 5, 10, 50, 100, 200, 300) if x <= k]
    report = {
        "data": what,
        "encoder": encoder.config(),
        "memory_size": len(mem),
        "k": k,
        "build_s": t_build,
        "producers": {},
    }
    curves = {}
    results = {}
    for producer in (OracleProducer(encoder), ConstantVelocityProducer(encoder)):
        t0 = time.perf_counter()
        res = mem.search(producer.produce(scenes), k)
        dt = time.perf_counter() - t0
        stats = candidate_stats(res, scenes.future, ks=ks)
        stats["search_ms_per_query"] = 1e3 * dt / len(res)
        report["producers"][producer.name] = stats
        curves[producer.name] = (ks, [stats[f"minADE@{x}"] for x in ks])
        results[producer.name] = res
    plots = {"min_ade_vs_k": str(out_dir / "min_ade_vs_k.png"), "bev": str(out_dir / "candidates_bev.png")}
    plot_min_ade_vs_k(curves, plots["min_ade_vs_k"], title=f"minADE@K, {args.encoder} keys")
    drawn = min(k, 50)
    plot_bev_panels(
        [
            {
                "candidates": results[name].trajectories[0][:drawn],
                "ground_truth": scenes.future[0],
                "chosen": results[name].trajectories[0][0],
                "history": scenes.history[0],
                "k_searched": k,
                "title": f"{name.replace('_', ' ')} query: best {drawn} of top-{k}",
            }
            for name in ("oracle", "constant_velocity")
        ],
        plots["bev"],
        title="scene 0: what each query retrieves (chosen = rank 1)",
    )
    report["plots"] = plots
    (out_dir / "demo.json").write_text(to_json(report, indent=2))
    if args.json:
        print(to_json(report, indent=2))
        return 0
    print(what)
    print(
        f"memory: {len(mem):,} trajectories, {args.encoder} encoder, keys {mem.dim}-d "
        f"(built in {t_build:.1f} s)\n"
    )
    cols = [f"minADE@{x}" for x in ks] + ["coverage@1m", "coverage@2m", "search_ms_per_query"]
    print("| producer | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for name, st in report["producers"].items():
        print(f"| {name} | " + " | ".join(f"{st[c]:.3f}" for c in cols) + " |")
    print(f"\nplots: {plots['min_ade_vs_k']}, {plots['bev']}\nreport: {out_dir / 'demo.json'}")
    return 0


def cmd_synth(args: Any) -> int:
    from .. import synth
    from ..data import save_windows

    s = synth.generate(args.n, seed=args.seed)
    save_windows(args.output, s.windows())
    report = {"output": args.output, "n": len(s), "logs": len(set(s.log.tolist())), "seed": args.seed}
    text = f"wrote {args.output}: {len(s):,} generated windows in {report['logs']:,} logs (seed {args.seed})"
    print(to_json(report, indent=2) if args.json else text)
    return 0


def register(sub: Any) -> None:
    g = sub.add_parser(
        "synth", help="write generated scenes (trajmem.synth) as a windows .npz for --data (no data needed)"
    )
    g.add_argument("output", help="windows file to write (.npz)")
    g.add_argument("--n", type=int, default=5000, help="number of windows")
    g.add_argument("--seed", type=int, default=42, help="generator seed (part of every log name)")
    g.set_defaults(func=cmd_synth)
    d = sub.add_parser("demo", help="build a memory, query it with held-out scenes, print statistics")
    d.add_argument(
        "--data",
        default=None,
        help="a windows .npz (the real_windows.npz schema, docs/data.md); default: generated trajectories",
    )
    d.add_argument("--n", type=int, default=20000, help="generated memory size")
    d.add_argument("--n-queries", type=int, default=500, help="number of held-out queries")
    d.add_argument("--k", type=int, default=300, help="neighbours per query")
    d.add_argument("--encoder", choices=ENCODERS, default="fourier", help="the key encoder")
    d.add_argument("--seed", type=int, default=42, help="seed of the generated trajectories and the split")
    d.add_argument("--out", default="trajmem-demo", help="directory for plots and demo.json")
    d.add_argument("--json", action="store_true", help="print the report as JSON")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)
