"""Trajectory-set commands: ``dedup``, ``vocab``, ``augment`` and ``coverage``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ..encoders import by_name
from .common import add_data_args, data_name, read_data, to_json, transform_set


def cmd_dedup(args: Any) -> int:
    from ..construct import merge_near_duplicates

    def work(traj: np.ndarray):
        m = merge_near_duplicates(traj, args.tolerance, progress=not args.quiet)
        text = f"kept {len(m.keep):,} of {len(traj):,} trajectories (merged within {args.tolerance:g} m ADE)"
        return (
            traj[m.keep],
            {"source_rows": m.keep, "counts": m.counts},
            {
                "kept": len(m.keep),
                "tolerance_m": args.tolerance,
            },
            text,
        )

    return transform_set(args, work)


def cmd_vocab(args: Any) -> int:
    from ..construct import kmeans_vocabulary

    def work(traj: np.ndarray):
        enc = by_name(args.encoder) if args.space == "key" else None
        v = kmeans_vocabulary(traj, args.centres, seed=args.seed, space=args.space, encoder=enc)
        report = {
            "centres": args.centres,
            "backend": v.backend,
            "smallest_cluster": int(v.sizes.min()),
            "largest_cluster": int(v.sizes.max()),
        }
        text = (
            f"{args.centres} k-means centres ({v.backend}, {args.space} space, "
            f"clusters of {v.sizes.min()}..{v.sizes.max()}) of {len(traj):,} trajectories"
        )
        return v.centres, {"cluster_size": v.sizes}, report, text

    return transform_set(args, work)


def cmd_augment(args: Any) -> int:
    from ..construct import augment

    def work(traj: np.ndarray):
        a = augment(traj)
        both = np.concatenate([traj, a.trajectories]) if args.include_original else a.trajectories
        prov = {"source_rows": a.source, "transform": a.transform, "parameter": a.parameter}
        text = (
            f"{len(a.trajectories):,} augmented trajectories inside the comfort bounds from "
            f"{len(traj):,} ({len(both):,} written)"
        )
        return both, prov, {"augmented": len(a.trajectories), "written": len(both)}, text

    return transform_set(args, work)


def _candidates(path: str) -> tuple[np.ndarray, np.ndarray | None]:
    """The trajectories of a memory-like input and its ``log`` column where it has one: a saved
    memory (.h5/.zarr), a windows file (train split) or a trajectory set (no logs)."""
    from ..data import read_scenes

    if Path(path).suffix in (".h5", ".hdf5", ".zarr"):
        from ..memory import TrajectoryMemory

        mem = TrajectoryMemory.load(path)
        logs = mem.metadata.get("log")
        return np.asarray(mem.trajectories), None if logs is None else np.asarray(logs).astype(str)
    w = read_scenes(path, "train")
    return w.future, (w.log.astype(str) if w.has_history else None)


def cmd_coverage(args: Any) -> int:
    import sys

    from tqdm.auto import tqdm

    from .._optional import require
    from .._progress import bar_disable
    from ..coverage import coverage_report
    from .common import own_logs, rows_of

    if args.plot:
        require("matplotlib", "plots", "coverage --plot")  # said before any work
    scenes = read_data(args)
    queries = scenes.future
    rows = []
    disable = bar_disable(not (args.quiet or args.json))
    for m in tqdm(args.memories, desc="coverage", disable=disable, leave=False):
        traj, logs = _candidates(m)
        kw: dict[str, Any] = {}
        if logs is not None:
            values, shared = own_logs(scenes, logs)
            if values is not None and args.exclude_own_log:
                kw = {"memory_logs": logs, "query_logs": values}
            elif shared.any() and not args.quiet:
                print(
                    f"trajmem coverage: warning: {int(shared.sum())} of {len(scenes)} queries come from "
                    f"logs in {m} and --no-exclude-own-log lets them match themselves",
                    file=sys.stderr,
                )
        elif not args.quiet:
            same = rows_of(traj, queries)
            if same.any():
                print(
                    f"trajmem coverage: warning: {int(same.sum())} of {len(scenes)} queries are rows of "
                    f"{m} (it has no log column to exclude them by): they match themselves",
                    file=sys.stderr,
                )
        rows.append({"memory": m, "own_log_excluded": bool(kw), **coverage_report(traj, queries, **kw)})
    if args.plot:
        from ..plots import plot_coverage_vs_size

        plot_coverage_vs_size(
            {Path(r["memory"]).name: ([r["size"]], [r["coverage@1m"]]) for r in rows}, args.plot
        )
    if args.json:
        print(to_json({"memories": rows, "plot": args.plot}, indent=2))
        return 0
    cols = ["size", "ade_mean", "ade_median", "fde_mean", "coverage@0.5m", "coverage@1m", "coverage@2m"]
    print(f"{len(queries):,} queries from {data_name(args)} ({args.split})")
    print("| memory | " + " | ".join(cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for r in rows:
        print(
            f"| {r['memory']} | "
            + " | ".join(f"{r[c]:.3f}" if c != "size" else f"{int(r[c]):,}" for c in cols)
            + " |"
        )
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def register(sub: Any) -> None:
    for name, func, helptext in (
        ("dedup", cmd_dedup, "merge near-duplicate trajectories (exact, ADE tolerance in metres)"),
        ("vocab", cmd_vocab, "a k-means vocabulary of trajectories (FAISS or scikit-learn)"),
        ("augment", cmd_augment, "kinematic augmentation inside the comfort bounds"),
    ):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("output", help="trajectory set to write (.npz, with provenance)")
        add_data_args(c, split="train", what="the input trajectories")
        if name == "dedup":
            c.add_argument("--tolerance", type=float, default=0.1, help="ADE in metres")
        if name == "vocab":
            c.add_argument("--centres", type=int, required=True, help="number of k-means centres")
            c.add_argument(
                "--space", choices=("trajectory", "key"), default="trajectory", help="where k-means runs"
            )
            c.add_argument("--encoder", default="fourier", help="the key encoder for --space key")
            c.add_argument("--seed", type=int, default=42, help="k-means seed")
        if name == "augment":
            c.add_argument("--include-original", action="store_true", help="write the input trajectories too")
        c.set_defaults(func=func)
    cv = sub.add_parser("coverage", help="nearest-memory ADE/FDE and coverage of held-out queries")
    cv.add_argument("memories", nargs="+", help="memories: .h5/.zarr, trajectory sets, windows (train split)")
    add_data_args(cv, split="test", what="the scenes whose logged futures are the queries")
    cv.add_argument(
        "--exclude-own-log",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="never count a memory row of the query's own log (needs a log column)",
    )
    cv.add_argument("--plot", default=None, help="write coverage@1m against memory size to this PNG")
    cv.set_defaults(func=cmd_coverage)
