"""The ``trajmem`` command. Errors go to stderr with exit code 2; ``--json`` prints results
as JSON on stdout."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import ConfigError, TrajmemError

ENCODERS = ("fourier", "coordinate")


def _encoder(name: str):
    from .encoders import CoordinateEncoder, FourierEncoder

    if name == "fourier":
        return FourierEncoder()
    if name == "coordinate":
        return CoordinateEncoder()
    from .encoders import TrajectoryEncoder

    return TrajectoryEncoder.load(name)  # a checkpoint directory


def _trajectory_scenes(traj: np.ndarray, name: str):
    """Scenes of a bare trajectory set: no history or speed; each row its own log."""
    from .data import Windows

    n = len(traj)
    return Windows(
        future=traj,
        history=np.zeros((n, 4, 3), np.float32),
        speed=np.zeros(n, np.float32),
        source=np.full(n, name),
        log=np.array([f"{name}/{i}" for i in range(n)]),
        t=np.zeros(n),
    )


def _scenes(path: str, split: str, seed: int = 42, hz: float = 10.0):
    """Trajectories (and, for windows files, scenes with history) from a data file."""
    from .data import from_navsim_poses, load_windows, split_by_log, subsample_vocabulary
    from .errors import DataFileError

    p = Path(path)
    if not p.exists():
        raise DataFileError(f"data file {path!r} does not exist")
    if p.suffix == ".npz" and _is_trajectory_set(p):
        try:
            with np.load(p, allow_pickle=False) as z:
                traj = z["trajectories"]
        except Exception as exc:  # object arrays (pickles) are never read
            raise DataFileError(f"cannot read {path!r}: {exc}") from None
        return _trajectory_scenes(from_navsim_poses(traj), p.stem)
    if p.suffix == ".npz":
        w = load_windows(p)
        if split == "all":
            return w
        tr, te = split_by_log(w.log_keys, groups=w.source, seed=seed)
        return w.subset(tr if split == "train" else te)
    if p.suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except Exception as exc:
            raise DataFileError(f"cannot read {path!r}: {exc}") from None
        traj = (
            from_navsim_poses(arr) if arr.ndim == 3 and arr.shape[1] == 8 else subsample_vocabulary(arr, hz)
        )
        return _trajectory_scenes(traj, p.stem)
    raise DataFileError(f"{path!r}: expected a windows .npz or a trajectories .npy")


def _is_trajectory_set(p: Path) -> bool:
    try:
        with np.load(p, allow_pickle=False) as z:
            return "trajectories" in z.files and "past" not in z.files
    except Exception:
        return False


def _memory_trajectories(path: str, split: str) -> np.ndarray:
    """Trajectories of a memory given as a saved memory, a trajectory set or a windows file."""
    if Path(path).suffix in (".h5", ".hdf5", ".zarr"):
        from .memory import TrajectoryMemory

        return np.asarray(TrajectoryMemory.load(path).trajectories)
    return _scenes(path, split).future


def _write_set(out: str, trajectories: np.ndarray, **provenance: np.ndarray) -> None:
    from .errors import ConfigError
    from .storage import atomic

    path = Path(out)
    if path.suffix != ".npz":
        raise ConfigError(f"the output must be an .npz trajectory set, got {out!r}")
    tmp = atomic.temp_sibling(path)
    with open(tmp, "wb") as fh:
        np.savez(fh, trajectories=trajectories, **provenance)
    atomic.replace(tmp, path)


def cmd_dedup(args) -> int:
    from .construct import merge_near_duplicates

    traj = _scenes(args.input, args.split).future
    m = merge_near_duplicates(traj, args.tolerance, progress=not args.quiet)
    _write_set(args.output, traj[m.keep], source_rows=m.keep, counts=m.counts)
    rep = {"input": len(traj), "kept": len(m.keep), "tolerance_m": args.tolerance, "output": args.output}
    print(
        json.dumps(rep)
        if args.json
        else f"kept {len(m.keep):,} of {len(traj):,} trajectories "
        f"(merged within {args.tolerance:g} m ADE) -> {args.output}"
    )
    return 0


def cmd_vocab(args) -> int:
    from .construct import kmeans_vocabulary

    traj = _scenes(args.input, args.split).future
    enc = _encoder(args.encoder) if args.space == "key" else None
    v = kmeans_vocabulary(traj, args.k, seed=args.seed, space=args.space, encoder=enc)
    _write_set(args.output, v.centres, cluster_size=v.sizes)
    rep = {
        "input": len(traj),
        "k": args.k,
        "backend": v.backend,
        "output": args.output,
        "smallest_cluster": int(v.sizes.min()),
        "largest_cluster": int(v.sizes.max()),
    }
    print(
        json.dumps(rep)
        if args.json
        else f"{args.k} k-means centres ({v.backend}, {args.space} space, "
        f"clusters of {v.sizes.min()}..{v.sizes.max()}) of {len(traj):,} trajectories -> {args.output}"
    )
    return 0


def cmd_augment(args) -> int:
    from .construct import augment

    traj = _scenes(args.input, args.split).future
    a = augment(traj)
    both = np.concatenate([traj, a.trajectories]) if args.include_original else a.trajectories
    _write_set(args.output, both, source_rows=a.source, transform=a.transform, parameter=a.parameter)
    rep = {"input": len(traj), "augmented": len(a.trajectories), "written": len(both), "output": args.output}
    print(
        json.dumps(rep)
        if args.json
        else f"{len(a.trajectories):,} augmented trajectories inside the "
        f"comfort bounds from {len(traj):,} ({len(both):,} written) -> {args.output}"
    )
    return 0


def cmd_coverage(args) -> int:
    from tqdm.auto import tqdm

    from .coverage import coverage_report

    queries = _scenes(args.queries, args.split).future
    rows = []
    for m in tqdm(args.memories, desc="coverage", disable=args.quiet or args.json, leave=False):
        traj = _memory_trajectories(m, "train")
        rows.append({"memory": m, **coverage_report(traj, queries)})
    if args.plot:
        from .plots import plot_coverage_vs_size

        plot_coverage_vs_size(
            {Path(r["memory"]).name: ([r["size"]], [r["coverage@1m"]]) for r in rows}, args.plot
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    cols = ["size", "ade_mean", "ade_median", "fde_mean", "coverage@0.5m", "coverage@1m", "coverage@2m"]
    print(f"{len(queries):,} queries from {args.queries} ({args.split})")
    print("| memory | " + " | ".join(cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for r in rows:
        print(
            f"| {r['memory']} | "
            + " | ".join(f"{r[c]:.3f}" if c != "size" else f"{int(r[c]):,}" for c in cols)
            + " |"
        )
    return 0


PRODUCERS = ("oracle", "constant_velocity", "constant_turn_rate", "medoid", "random")


def _producer(name: str, encoder, memory):
    from . import query as q

    return {
        "oracle": lambda: q.OracleProducer(encoder),
        "constant_velocity": lambda: q.ConstantVelocityProducer(encoder),
        "constant_turn_rate": lambda: q.ConstantTurnRateProducer(encoder),
        "medoid": lambda: q.MedoidProducer(memory),
        "random": lambda: q.RandomProducer(memory),
    }[name]()


def _memory_encoder(memory, override: str | None):
    from .encoders import from_config

    if override:
        return _encoder(override)
    return from_config(memory.encoder_config or {})


def _dask_client(address: str):
    """A ``dask.distributed.Client`` for a scheduler address, or ``local:N`` for a LocalCluster
    of N worker processes on this machine."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--dask needs the 'dask' extra: pip install trajmem[dask]") from None
    if address.startswith("local:"):
        text = address.split(":", 1)[1] or "2"
        if not text.isdigit() or int(text) < 1:
            raise ConfigError(f"--dask local:N needs a positive number of workers N, got {address!r}")
        n = int(text)
        return Client(
            LocalCluster(n_workers=n, threads_per_worker=1, dashboard_address=None, silence_logs=40)
        )
    return Client(address)


def cmd_build_sharded(args, scenes, enc) -> int:
    import zarr

    from .sharded import build_sharded, exists, is_url, join

    root = args.output  # a directory or an fsspec URL
    if not is_url(root):
        Path(root).mkdir(parents=True, exist_ok=True)
    src = join(root, "source.zarr")
    if not exists(src):  # the chunked trajectory array the workers read
        from .storage.fsspec_store import options

        arr = zarr.create_array(
            src,
            storage_options=options(src) if is_url(src) else None,
            shape=scenes.future.shape,
            chunks=(args.shard_rows, *scenes.future.shape[1:]),
            dtype="float32",
        )
        arr[:] = scenes.future
    with _dask_client(args.dask) as client:
        rep = build_sharded(src, enc, root, shard_rows=args.shard_rows, client=client)
    info = {
        "output": root,
        "n": rep.rows,
        "shards": rep.shards,
        "built": rep.built,
        "skipped": rep.skipped,
        "fingerprint": enc.fingerprint,
    }
    print(
        json.dumps(info, indent=2)
        if args.json
        else f"built {root}: {rep.rows:,} trajectories in {rep.shards} "
        f"shards ({rep.built} built, {rep.skipped} already there)"
    )
    return 0


def cmd_build(args) -> int:
    from .errors import ConcurrentWriteError
    from .memory import TrajectoryMemory

    if not args.dask and not args.overwrite and Path(args.output).exists():
        try:
            TrajectoryMemory.inspect(args.output)
        except TrajmemError:
            pass  # not a readable memory: the save names the problem
        else:  # said before encoding anything
            raise ConcurrentWriteError(
                f"{args.output!r} already holds a memory; pass --overwrite to replace it"
            )
    scenes = _scenes(args.data, args.split, hz=args.hz)
    enc = _encoder(args.encoder)
    if args.dask:
        return cmd_build_sharded(args, scenes, enc)
    meta = {"source": scenes.source, "log": scenes.log_keys, "t": scenes.t}
    counts = None
    if Path(args.data).suffix == ".npz" and _is_trajectory_set(Path(args.data)):
        # provenance of dedup / vocab / augment sets travels as metadata (counts as counts)
        with np.load(args.data, allow_pickle=False) as z:
            n = len(scenes.future)
            extra = {k: z[k] for k in z.files if k != "trajectories" and z[k].shape == (n,)}
        counts = extra.pop("counts", None)
        meta = {"source": scenes.source, **extra}
    if counts is not None and args.dedup is None:
        mem = TrajectoryMemory.from_keys(
            enc.encode(scenes.future),
            scenes.future,
            fingerprint=enc.fingerprint,
            normalization=enc.normalization,
            metadata=meta,
            counts=counts,
            encoder_config=enc.config(),
        )
    else:
        mem = TrajectoryMemory.build(
            scenes.future, enc, metadata=meta, dedup=args.dedup, progress=not args.quiet
        )
    mem.save(args.output, overwrite=args.overwrite)
    info = {
        "output": args.output,
        "n": len(mem),
        "dim": mem.dim,
        "fingerprint": mem.fingerprint,
        "encoder": enc.config(),
    }
    print(
        json.dumps(info, indent=2)
        if args.json
        else f"built {args.output}: {len(mem):,} trajectories, keys {mem.dim}-d, {enc.config()['class']}"
    )
    return 0


def _run_queries(args):
    from .memory import TrajectoryMemory

    scenes = _scenes(args.data, args.split, hz=args.hz)
    if args.limit and args.limit < len(scenes):
        scenes = scenes.subset(np.arange(args.limit))
    from .sharded import is_sharded

    if getattr(args, "dask", None) or is_sharded(args.memory):
        from .encoders import from_config
        from .sharded import ShardedMemory

        if args.producer in ("medoid", "random"):
            raise ConfigError(f"the {args.producer} producer needs a single memory, not a sharded one")
        client = _dask_client(args.dask) if getattr(args, "dask", None) else None
        try:
            sm = ShardedMemory.open(args.memory, client=client)
            enc = _encoder(args.encoder) if args.encoder else from_config(sm.manifest["encoder"])
            query = _producer(args.producer, enc, None).produce(scenes)
            return sm, scenes, sm.search(query, min(args.k, len(sm)))
        finally:
            if client is not None:
                client.close()
    mem = TrajectoryMemory.load(args.memory)
    enc = _memory_encoder(mem, args.encoder)
    query = _producer(args.producer, enc, mem).produce(scenes)
    exclude = {"log": scenes.log_keys} if args.exclude_own_log and "log" in mem.metadata else None
    return mem, scenes, mem.search(query, min(args.k, len(mem)), exclude=exclude)


def cmd_search(args) -> int:
    mem, scenes, res = _run_queries(args)
    if args.out:
        np.savez(args.out, ids=res.ids, scores=res.scores, trajectories=res.trajectories)
    if args.json:
        print(json.dumps({"ids": res.ids.tolist(), "scores": res.scores.tolist()}))
        return 0
    for b in range(min(len(res), args.show)):
        top = ", ".join(f"{i}:{s:.4f}" for i, s in zip(res.ids[b, :5], res.scores[b, :5]))
        print(f"query {b}: {top}{' …' if res.k > 5 else ''}")
    print(f"{len(res)} queries, k = {res.k}" + (f"; results in {args.out}" if args.out else ""))
    return 0


def cmd_stats(args) -> int:
    from .stats import candidate_stats

    mem, scenes, res = _run_queries(args)
    st = candidate_stats(res, scenes.future, ego_speed=scenes.speed)
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    print(f"{args.memory}: {len(mem):,} trajectories; {len(res)} queries ({args.producer}), k = {res.k}")
    for key, v in st.items():
        print(f"  {key:<22} {v:.4f}")
    return 0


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
    if args.mirror:  # mirror images: y and heading negated
        mirror = train.copy()
        mirror[..., 1:] *= -1
        train = np.concatenate([train, mirror])
    sizes = {} if args.dropout is None else {"dropout": args.dropout}
    cfg = TrajectoryEncoderConfig.small(**sizes) if args.size == "small" else TrajectoryEncoderConfig(**sizes)
    recipe = {"lr": args.lr, "batch_size": args.batch_size}
    tc = TrainConfig(
        **{k: v for k, v in recipe.items() if v is not None},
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


def cmd_bench(args) -> int:
    from .eval import bench_indexes, holdout_queries
    from .memory import TrajectoryMemory

    mem = TrajectoryMemory.load(args.memory)
    specs = args.index or _default_bench_indexes()
    if args.queries:
        q = np.load(args.queries, allow_pickle=False)
        q = mem.query_keys(q, unchecked=True)
        excl = None
    else:
        q, excl = holdout_queries(mem, args.n_queries, seed=args.seed)
    k = min(args.k, len(mem) - (0 if excl is None else 1))
    build: dict[str, dict] = {"reduced": {"k": k}}
    names = []
    for spec in specs:
        if spec == "torch:bfloat16":  # a name for the torch index in bf16
            build[spec] = {"precision": "bfloat16"}
        names.append(spec)
    for spec in names:
        if spec != "flat" and spec not in mem.indexes:
            base = "torch" if spec.startswith("torch") else spec
            mem.add_index(
                base, name=spec, directory=None if not args.no_save else False, **build.get(spec, {})
            )
    params = {s: {"nprobe": args.nprobe} for s in names if s.startswith("faiss:IVF")}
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
    b = sub.add_parser("build", help="encode trajectories and save a memory (.h5 or .zarr)")
    b.add_argument("output", help="memory file to write (.h5, .hdf5 or .zarr)")
    b.add_argument(
        "--data", required=True, help="windows .npz, or trajectories .npy ((N,8,3), or (N,40,3) at 10 Hz)"
    )
    b.add_argument(
        "--split",
        choices=("train", "test", "all"),
        default="train",
        help="for windows files: which part of the split by log (default train)",
    )
    b.add_argument("--encoder", default="fourier", help="fourier, coordinate, or a checkpoint directory")
    b.add_argument("--dedup", choices=("exact",), default=None)
    b.add_argument(
        "--dask",
        default=None,
        help="build a sharded memory (OUTPUT is a directory or an fsspec URL such as "
        "s3://bucket/m) on this Dask scheduler address, or local:N for N local worker processes",
    )
    b.add_argument("--shard-rows", type=int, default=100_000, help="rows per shard with --dask")
    b.add_argument("--hz", type=float, default=10.0, help="sampling rate of an (N, 40, 3) vocabulary")
    b.add_argument(
        "--overwrite", action="store_true", help="replace a memory already at OUTPUT (refused otherwise)"
    )
    b.add_argument("--json", action="store_true")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=cmd_build)
    for name, func, helptext in (
        ("search", cmd_search, "query a saved memory and print the top-K"),
        ("stats", cmd_stats, "candidate-set statistics of a producer on a memory"),
    ):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("memory", help="a saved memory (.h5, .hdf5, .zarr; .zarr and sharded: also a URL)")
        c.add_argument("--data", required=True, help="scenes: a windows .npz (or trajectories .npy)")
        c.add_argument("--split", choices=("train", "test", "all"), default="test")
        c.add_argument("--producer", choices=PRODUCERS, default="oracle")
        c.add_argument("--k", type=int, default=300)
        c.add_argument("--limit", type=int, default=0, help="use only the first N scenes")
        c.add_argument("--encoder", default=None, help="override the memory's recorded encoder")
        c.add_argument("--exclude-own-log", action="store_true", help="never retrieve a scene's own log")
        c.add_argument(
            "--dask", default=None, help="search a sharded memory on this Dask scheduler (or local:N)"
        )
        c.add_argument("--hz", type=float, default=10.0)
        c.add_argument("--json", action="store_true")
        if name == "search":
            c.add_argument("--out", default=None, help="write ids, scores, trajectories to this .npz")
            c.add_argument("--show", type=int, default=5, help="queries to print")
        c.set_defaults(func=func)
    for name, func, helptext in (
        ("dedup", cmd_dedup, "merge near-duplicate trajectories (exact, ADE tolerance in metres)"),
        ("vocab", cmd_vocab, "a k-means vocabulary of trajectories (FAISS or scikit-learn)"),
        ("augment", cmd_augment, "kinematic augmentation inside the comfort bounds"),
    ):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("input", help="windows .npz, trajectory set .npz or trajectories .npy")
        c.add_argument("output", help="trajectory set to write (.npz, with provenance)")
        c.add_argument("--split", choices=("train", "test", "all"), default="train")
        c.add_argument("--json", action="store_true")
        c.add_argument("--quiet", action="store_true")
        if name == "dedup":
            c.add_argument("--tolerance", type=float, default=0.1, help="ADE in metres (default 0.1)")
        if name == "vocab":
            c.add_argument("--k", type=int, required=True)
            c.add_argument("--space", choices=("trajectory", "key"), default="trajectory")
            c.add_argument("--encoder", default="fourier", help="for --space key")
            c.add_argument("--seed", type=int, default=42)
        if name == "augment":
            c.add_argument("--include-original", action="store_true")
        c.set_defaults(func=func)
    cv = sub.add_parser("coverage", help="nearest-memory ADE/FDE and coverage of held-out queries")
    cv.add_argument("memories", nargs="+", help="memories: .h5/.zarr, trajectory sets, windows (train split)")
    cv.add_argument("--queries", required=True, help="windows .npz of the queries")
    cv.add_argument("--split", choices=("train", "test", "all"), default="test")
    cv.add_argument("--plot", default=None, help="write coverage@1m against memory size to this PNG")
    cv.add_argument("--json", action="store_true")
    cv.add_argument("--quiet", action="store_true")
    cv.set_defaults(func=cmd_coverage)
    t = sub.add_parser("train-encoder", help="train the Stage-1 trajectory autoencoder (needs torch)")
    t.add_argument("--data", required=True, help="windows .npz (split by log for validation)")
    t.add_argument("--vocab", default=None, help="optional (N, 8, 3) .npy joining the training set")
    t.add_argument("--size", choices=("small", "paper"), default="small")
    t.add_argument("--epochs", type=int, default=40)
    t.add_argument("--max-steps", type=int, default=None)
    t.add_argument("--max-seconds", type=float, default=None)
    t.add_argument("--amp", choices=("auto", "bf16", "off"), default="auto")
    t.add_argument("--lr", type=float, default=None, help="AdamW learning rate (default 2e-4)")
    t.add_argument("--batch-size", type=int, default=None, help="default 256")
    t.add_argument("--dropout", type=float, default=None, help="default 0.1")
    t.add_argument("--mirror", action="store_true", help="add the mirror image of every trajectory")
    t.add_argument("--seed", type=int, default=42)
    t.add_argument(
        "--out", default=None, help="checkpoint directory (default: $TRAJMEM_CACHE/encoders/stage1-SIZE)"
    )
    t.add_argument("--json", action="store_true")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train_encoder)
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
    return p


_WRITES = {"build": ("output",), "search": ("out",), "dedup": ("output",), "vocab": ("output",),
           "augment": ("output",), "coverage": ("plot",)}  # fmt: skip


def _check_outputs(args) -> None:
    """Every file a command will write has an existing directory: said before any work."""
    for attr in _WRITES.get(getattr(args, "command", None), ()):
        value = getattr(args, attr, None)
        if not value or "://" in str(value):
            continue
        parent = Path(os.path.abspath(value)).parent
        if not parent.is_dir():
            raise ConfigError(f"the directory {str(parent)!r} of {value!r} does not exist")
        if not os.access(parent, os.W_OK):
            raise ConfigError(f"the directory {str(parent)!r} of {value!r} is not writable")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "bench" and args.batch is None:
        args.batch = [1, 64]
    try:
        _check_outputs(args)
        return int(args.func(args) or 0)
    except TrajmemError as exc:
        print(f"trajmem {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one line, never a traceback (TRAJMEM_DEBUG=1 shows it)
        if os.environ.get("TRAJMEM_DEBUG"):
            raise
        detail = f"{os.strerror(exc.errno)}: " if isinstance(exc, OSError) and exc.errno else ""
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"trajmem {args.command}: error: {detail}{msg} ({type(exc).__name__})", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
