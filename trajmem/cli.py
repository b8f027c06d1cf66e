"""The ``trajmem`` command. Errors go to stderr with exit code 2; ``--json`` prints results
as JSON on stdout."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import TrajmemError

ENCODERS = ("fourier", "coordinate")


def _encoder(name: str):
    from .encoders import CoordinateEncoder, FourierEncoder

    return FourierEncoder() if name == "fourier" else CoordinateEncoder()


def _demo_scenes(args):
    """(memory trajectories, memory metadata, query scenes, description)."""
    if args.data is None:
        from . import synth

        mem = synth.generate(args.n, seed=args.seed)
        queries = synth.generate(args.queries, seed=args.seed + 1)  # held out: another seed
        return (
            mem.future,
            {"scenario": mem.scenario, "log": mem.log},
            queries,
            (
                f"trajmem.synth: {args.n:,} generated memory trajectories (seed {args.seed}), "
                f"{args.queries:,} held-out queries (seed {args.seed + 1})"
            ),
        )
    from .data import load_windows, split_by_log

    w = load_windows(args.data)
    train, test = split_by_log(w.log_keys, groups=w.source, seed=args.seed)
    mem_w, q_w = w.subset(train), w.subset(test)
    if args.queries < len(q_w):
        pick = np.random.default_rng(args.seed).choice(len(q_w), args.queries, replace=False)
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


def cmd_demo(args) -> int:
    from .memory import TrajectoryMemory
    from .plots import plot_candidates_bev, plot_min_ade_vs_k
    from .query import ConstantVelocityProducer, OracleProducer
    from .stats import candidate_stats

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    traj, meta, scenes, what = _demo_scenes(args)
    encoder = _encoder(args.encoder)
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
    plots = {
        "min_ade_vs_k": str(
            plot_min_ade_vs_k(curves, out_dir / "min_ade_vs_k.png", title=f"minADE@K, {args.encoder} keys")
        ),
    }
    res = results["oracle"]
    plots["bev"] = str(
        plot_candidates_bev(
            res.trajectories[0][: min(k, 50)],
            scenes.future[0],
            out_dir / "candidates_bev.png",
            chosen=res.trajectories[0][0],
            history=scenes.history[0],
            title=f"scene 0: oracle top-{min(k, 50)}",
        )
    )
    report["plots"] = plots
    (out_dir / "demo.json").write_text(json.dumps(report, indent=2))
    if args.json:
        print(json.dumps(report, indent=2))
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


def cmd_info(args) -> int:
    from .storage import inspect

    info = inspect(args.path)
    if args.json:
        print(json.dumps(info.as_dict(), indent=2))
        return 0
    enc = info.encoder or {}
    rows = [
        ("path", info.path),
        (
            "container",
            f"{info.container} (format version {info.format_version}, trajmem {info.trajmem_version})",
        ),
        ("trajectories", f"{info.n:,} x ({info.horizon}, 3)"),
        (
            "keys",
            f"{info.n:,} x {info.dim:,} {info.key_dtype} (latent {info.latent_shape[0]} x "
            f"{info.latent_shape[1]}), {info.key_bytes / 1e6:,.1f} MB",
        ),
        ("normalization", info.normalization),
        ("encoder", enc.get("class", "unknown")),
        ("fingerprint", info.fingerprint),
        ("checkpoint", info.encoder_checkpoint or "-"),
        ("metadata", ", ".join(info.metadata_columns) or "-"),
        ("duplicate counts", "yes" if info.has_counts else "no"),
        ("on disk", f"{info.bytes_on_disk / 1e6:,.1f} MB"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0


def cmd_train_encoder(args) -> int:
    from .cache import cache_dir
    from .data import load_windows, split_by_log
    from .encoders.training import TrainConfig, evaluate, train_autoencoder
    from .encoders.transformer import TrajectoryEncoderConfig

    w = load_windows(args.data)
    train_idx, val_idx = split_by_log(w.log_keys, groups=w.source, seed=args.seed)
    train = w.future[train_idx]
    if args.vocab:
        vocab = np.load(args.vocab, allow_pickle=False)
        train = np.concatenate([train, vocab.astype(np.float32)])
    cfg = TrajectoryEncoderConfig.small() if args.size == "small" else TrajectoryEncoderConfig()
    tc = TrainConfig(
        epochs=args.epochs,
        amp=args.amp,
        max_steps=args.max_steps,
        max_seconds=args.max_seconds,
        seed=args.seed,
    )
    out = Path(args.out) if args.out else cache_dir("encoders", f"stage1-{args.size}")
    r = train_autoencoder(
        train, w.future[val_idx], config=cfg, train_config=tc, checkpoint_dir=out, progress=not args.quiet
    )
    val = w.subset(val_idx)
    per_source = {}
    for src in sorted(set(val.source)):
        sel = val.source == src
        per_source[src] = evaluate(r.encoder, val.future[sel])
    report = {
        **r.summary(),
        "checkpoint": r.checkpoint,
        "val_per_source": per_source,
        "val_pooled": evaluate(r.encoder, val.future),
        "n_train": len(train),
        "n_val": len(val),
    }
    if args.json:
        print(json.dumps(report, indent=2, default=float))
        return 0
    print(
        f"trained {args.size} encoder: {r.steps} steps in {r.seconds:.0f} s (amp {r.amp}); "
        f"best epoch {r.best_epoch}"
    )
    print(
        f"validation ADE {report['val_pooled']['ade']:.3f} m, FDE {report['val_pooled']['fde']:.3f} m "
        f"(untrained ADE {r.untrained_val_ade:.2f} m)"
    )
    for src, ev in per_source.items():
        print(f"  {src:<10} ADE {ev['ade']:.3f} m  FDE {ev['fde']:.3f} m")
    print(f"checkpoint: {r.checkpoint}  fingerprint: {r.encoder.fingerprint}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trajmem", description="Trajectory memory for retrieval-based planners.")
    p.add_argument("--version", action="version", version=f"trajmem {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="build a memory, query it with held-out scenes, print statistics")
    d.add_argument(
        "--data",
        default=None,
        help="a windows .npz (e.g. ../shared/data/real_windows.npz); default: generated trajectories",
    )
    d.add_argument("--n", type=int, default=20000, help="generated memory size (default 20000)")
    d.add_argument("--queries", type=int, default=500, help="number of held-out queries (default 500)")
    d.add_argument("--k", type=int, default=300, help="candidates per query (default 300)")
    d.add_argument("--encoder", choices=ENCODERS, default="fourier")
    d.add_argument("--seed", type=int, default=42)
    d.add_argument("--out", default="trajmem-demo", help="directory for plots and demo.json")
    d.add_argument("--json", action="store_true", help="print the report as JSON")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)
    i = sub.add_parser("info", help="describe a saved memory from its header (no keys are read)")
    i.add_argument("path", help="a memory file (.h5, .hdf5) or store (.zarr)")
    i.add_argument("--json", action="store_true", help="print the header facts as JSON")
    i.set_defaults(func=cmd_info)
    t = sub.add_parser("train-encoder", help="train the Stage-1 trajectory autoencoder (needs torch)")
    t.add_argument("--data", required=True, help="windows .npz (split by log for validation)")
    t.add_argument("--vocab", default=None, help="optional (N, 8, 3) .npy joining the training set")
    t.add_argument("--size", choices=("small", "paper"), default="small")
    t.add_argument("--epochs", type=int, default=40)
    t.add_argument("--max-steps", type=int, default=None)
    t.add_argument("--max-seconds", type=float, default=None)
    t.add_argument("--amp", choices=("auto", "bf16", "off"), default="auto")
    t.add_argument("--seed", type=int, default=42)
    t.add_argument(
        "--out", default=None, help="checkpoint directory (default: $TRAJMEM_CACHE/encoders/stage1-SIZE)"
    )
    t.add_argument("--json", action="store_true")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train_encoder)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except TrajmemError as exc:
        print(f"trajmem {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
