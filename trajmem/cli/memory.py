"""Memory commands: ``build``, ``search``, ``stats`` and ``info``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..data import is_trajectory_set
from ..encoders import by_name
from ..errors import ConfigError, TrajmemError
from ..producers import PRODUCERS
from ..producers import by_name as producer_by_name
from .common import (
    add_data_args,
    add_worker_memory,
    dask_client,
    data_name,
    memory_encoder,
    own_logs,
    read_data,
    rows_of,
    to_json,
)


def cmd_build_sharded(args: Any, scenes: Any, enc: Any) -> int:
    import zarr

    from ..sharded import build_sharded
    from ..storage.fsspec_store import is_url
    from ..storage.locations import exists, join

    root = args.output  # a directory or an fsspec URL
    if not is_url(root):
        Path(root).mkdir(parents=True, exist_ok=True)
    src = join(root, "source.zarr")
    if not exists(src):  # the chunked trajectory array the workers read
        from ..storage.fsspec_store import options

        arr = zarr.create_array(
            src,
            storage_options=options(src) if is_url(src) else None,
            shape=scenes.future.shape,
            chunks=(args.shard_rows, *scenes.future.shape[1:]),
            dtype="float32",
        )
        arr[:] = scenes.future
    with dask_client(args.dask, args.worker_memory) as client:
        rep = build_sharded(
            src,
            enc,
            root,
            shard_rows=args.shard_rows,
            client=client,
            metadata=_build_metadata(args, scenes)[0],
            shard_format=args.shard_format,
        )
    info = {
        "output": root,
        "n": rep.rows,
        "shards": rep.shards,
        "built": rep.built,
        "skipped": rep.skipped,
        "fingerprint": enc.fingerprint,
    }
    print(
        to_json(info, indent=2)
        if args.json
        else f"built {root}: {rep.rows:,} trajectories in {rep.shards} "
        f"shards ({rep.built} built, {rep.skipped} already there)"
    )
    return 0


def _build_metadata(args: Any, scenes: Any) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """The metadata columns (and duplicate counts) a memory built from ``scenes`` keeps: the
    windows' ``source``/``log``/``t`` (``track``), or a trajectory set's provenance columns."""
    if args.data and Path(args.data).suffix == ".npz" and is_trajectory_set(Path(args.data)):
        # provenance of dedup / vocab / augment sets travels as metadata (counts as counts)
        with np.load(args.data, allow_pickle=False) as z:
            n = len(scenes.future)
            extra = {k: z[k] for k in z.files if k != "trajectories" and z[k].shape == (n,)}
        counts = extra.pop("counts", None)
        return {"source": scenes.source, **extra}, counts
    return scenes.metadata(), None


def cmd_build(args: Any) -> int:
    from ..errors import ConcurrentWriteError
    from ..memory import TrajectoryMemory

    scenes = read_data(args)  # the input first: a bad input is named before the output
    enc = by_name(args.encoder)
    if not args.dask and not args.overwrite and Path(args.output).exists():
        try:
            TrajectoryMemory.inspect(args.output)
        except TrajmemError:
            pass  # not a readable memory: the save names the problem
        else:  # said before encoding anything
            raise ConcurrentWriteError(
                f"{args.output!r} already holds a memory; pass --overwrite to replace it"
            )
    if args.dask:
        return cmd_build_sharded(args, scenes, enc)
    meta, counts = _build_metadata(args, scenes)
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
        "data": data_name(args),
        "n": len(mem),
        "dim": mem.dim,
        "fingerprint": mem.fingerprint,
        "encoder": enc.config(),
    }
    print(
        to_json(info, indent=2)
        if args.json
        else f"built {args.output}: {len(mem):,} trajectories, keys {mem.dim}-d, {enc.config()['class']}"
    )
    return 0


def _warn(args: Any, text: str) -> None:
    print(f"trajmem {args.command}: warning: {text}", file=sys.stderr)


def _check_own_rows(args: Any, mem: Any, scenes: Any, exclude: Any, logs: np.ndarray | None) -> None:
    """Warn when the queries' own trajectories can be retrieved: their logs are in the memory
    and not excluded, or (without a log column) their futures are rows of the memory."""
    if exclude is not None or args.quiet:
        return
    if logs is not None:
        _, shared = own_logs(scenes, logs)
        if shared.any():
            _warn(
                args,
                f"{int(shared.sum())} of {len(scenes)} queries come from logs in the memory "
                "and --no-exclude-own-log lets them retrieve themselves (minADE then measures recall)",
            )
        return
    if mem is None:
        return
    same = rows_of(mem.trajectories, scenes.future)
    if same.any():
        _warn(
            args,
            f"{int(same.sum())} of {len(scenes)} queries are rows of the memory (it has no log "
            "column to exclude them by): they retrieve themselves",
        )


def _own_log_exclusion(args: Any, scenes: Any, logs: np.ndarray | None) -> dict | None:
    """``{"log": ...}`` excluding each query's own log (in the memory's spelling) where the
    memory holds it and ``--exclude-own-log`` is on; else ``None``."""
    if not args.exclude_own_log or logs is None:
        return None
    values, _ = own_logs(scenes, logs)
    return None if values is None else {"log": values}


def _run_queries(args):
    from ..memory import TrajectoryMemory

    scenes = read_data(args)
    if args.limit and args.limit < len(scenes):
        scenes = scenes.subset(np.arange(args.limit))
    from ..sharded import is_sharded

    if getattr(args, "dask", None) or is_sharded(args.memory):
        from ..encoders import from_config
        from ..sharded import ShardedMemory

        if args.producer in ("medoid", "random"):
            raise ConfigError(f"the {args.producer} producer needs a single memory, not a sharded one")
        client = dask_client(args.dask, args.worker_memory) if getattr(args, "dask", None) else None
        try:
            sm = ShardedMemory.open(args.memory, client=client)
            enc = by_name(args.encoder) if args.encoder else from_config(sm.manifest["encoder"])
            query = producer_by_name(args.producer, enc, None).produce(scenes)
            logs = sm.column_values("log") if "log" in sm.metadata_columns else None
            exclude = _own_log_exclusion(args, scenes, logs)
            _check_own_rows(args, None, scenes, exclude, logs)
            return sm, scenes, sm.search(query, args.k, exclude=exclude)
        finally:
            if client is not None:
                client.close()
    mem = TrajectoryMemory.load(args.memory)
    enc = memory_encoder(mem, args.encoder)
    query = producer_by_name(args.producer, enc, mem).produce(scenes)
    logs = mem.metadata["log"] if "log" in mem.metadata else None
    exclude = _own_log_exclusion(args, scenes, logs)
    _check_own_rows(args, mem, scenes, exclude, logs)
    return mem, scenes, mem.search(query, args.k, exclude=exclude)


def cmd_search(args: Any) -> int:
    mem, scenes, res = _run_queries(args)
    if args.out:
        from ..storage import atomic

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, ids=res.ids, scores=res.scores, trajectories=res.trajectories)

        atomic.write_file(Path(args.out), write)
    if args.json:
        print(to_json({"ids": res.ids.tolist(), "scores": res.scores.tolist()}))
        return 0
    for b in range(min(len(res), args.show)):
        top = ", ".join(f"{i}:{s:.4f}" for i, s in zip(res.ids[b, :5], res.scores[b, :5]))
        print(f"query {b}: {top}{' …' if res.k > 5 else ''}")
    print(f"{len(res)} queries, k = {res.k}" + (f"; results in {args.out}" if args.out else ""))
    return 0


def cmd_stats(args: Any) -> int:
    from ..stats import candidate_stats

    mem, scenes, res = _run_queries(args)
    st = candidate_stats(res, scenes.future, ego_speed=scenes.speed)
    if args.json:
        print(to_json(st, indent=2))
        return 0
    print(f"{args.memory}: {len(mem):,} trajectories; {len(res)} queries ({args.producer}), k = {res.k}")
    for key, v in st.items():
        print(f"  {key:<22} {v:.4f}")
    return 0


def _info_sharded(args: Any) -> int:
    """``info`` of a sharded memory: its manifest and shard 0's header (no keys are read)."""
    from ..index.cpu import summary as cpu_summary
    from ..index.kernels import status as kernel_status
    from ..sharded import ShardedMemory
    from ..storage import inspect
    from ..storage.locations import join

    sm = ShardedMemory.open(args.path)
    first = inspect(join(sm.root, sm.shards[0]["path"])) if sm.shards else None
    rows_per = [int(s["stop"]) - int(s["start"]) for s in sm.shards]
    lat = sm.manifest.get("latent_shape") or (first.latent_shape if first else (0, 0))
    report = {
        "path": sm.root,
        "container": "sharded",
        "format_version": sm.manifest.get("version"),
        "n": len(sm),
        "shards": len(sm.shards),
        "rows_per_shard": [min(rows_per, default=0), max(rows_per, default=0)],
        "latent_shape": list(lat),
        "dim": int(lat[0]) * int(lat[1]),
        "normalization": sm.manifest.get("normalization") or (first.normalization if first else None),
        "encoder": sm.manifest.get("encoder"),
        "fingerprint": sm.fingerprint,
        "metadata_columns": sm.metadata_columns,
        "key_dtype": first.key_dtype if first else None,
        "rescore_kernel": kernel_status(),
    }
    if args.json:
        print(to_json(report, indent=2))
        return 0
    rows = [
        ("path", sm.root),
        ("container", f"sharded: {len(sm.shards)} zarr shards (manifest version {report['format_version']})"),
        (
            "trajectories",
            f"{len(sm):,} ({report['rows_per_shard'][0]:,}–{report['rows_per_shard'][1]:,} a shard)",
        ),
        ("keys", f"{len(sm):,} x {report['dim']:,} {report['key_dtype']} (latent {lat[0]} x {lat[1]})"),
        ("normalization", str(report["normalization"])),
        ("encoder", (report["encoder"] or {}).get("class", "unknown")),
        ("fingerprint", sm.fingerprint),
        ("metadata", ", ".join(sm.metadata_columns) or "-"),
        ("re-score kernel", kernel_status()),
        ("this CPU", cpu_summary()),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0


def cmd_info(args: Any) -> int:
    from ..index.cpu import features as cpu_features
    from ..index.cpu import summary as cpu_summary
    from ..index.kernels import status as kernel_status
    from ..sharded import is_sharded
    from ..storage import inspect

    if is_sharded(args.path):
        return _info_sharded(args)
    info = inspect(args.path)
    if args.json:
        print(to_json({**info.as_dict(), "rescore_kernel": kernel_status(), "cpu": cpu_features()}, indent=2))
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
        ("re-score kernel", kernel_status()),
        ("this CPU", cpu_summary()),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0


def register(sub: Any) -> None:
    i = sub.add_parser("info", help="describe a saved memory from its header (no keys are read)")
    i.add_argument("path", help="a memory file (.h5, .hdf5), store (.zarr) or sharded memory directory")
    i.set_defaults(func=cmd_info)
    b = sub.add_parser("build", help="encode trajectories and save a memory (.h5 or .zarr)")
    b.add_argument("output", help="memory file to write (.h5, .hdf5 or .zarr)")
    add_data_args(b, split="train", what="trajectories of the memory")
    b.add_argument("--encoder", default="fourier", help="fourier, coordinate, or a checkpoint directory")
    b.add_argument("--dedup", choices=("exact",), default=None, help="merge exact duplicates into counts")
    b.add_argument(
        "--dask",
        default=None,
        help="build a sharded memory (OUTPUT is a directory or an fsspec URL such as "
        "s3://bucket/m) on this Dask scheduler address, or local:N for N local worker processes",
    )
    b.add_argument("--shard-rows", type=int, default=100_000, help="rows per shard with --dask")
    b.add_argument(
        "--shard-format",
        choices=("zarr", "h5"),
        default="zarr",
        help="container of each shard with --dask: zarr (any file system) or h5 (local: mapped in place)",
    )
    add_worker_memory(b)
    b.add_argument(
        "--overwrite", action="store_true", help="replace a memory already at OUTPUT (refused otherwise)"
    )
    b.set_defaults(func=cmd_build)
    for name, func, helptext in (
        ("search", cmd_search, "query a saved memory and print the top-K"),
        ("stats", cmd_stats, "candidate-set statistics of a producer on a memory"),
    ):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("memory", help="a saved memory (.h5, .hdf5, .zarr; .zarr and sharded: also a URL)")
        add_data_args(c, split="test", what="the scenes whose queries are searched")
        c.add_argument(
            "--producer",
            choices=PRODUCERS,
            default="constant_velocity",
            help="how a scene becomes a query (oracle: the logged future itself, an upper bound)",
        )
        c.add_argument("--k", type=int, default=300, help="neighbours per query (at most the memory's size)")
        c.add_argument("--limit", type=int, default=0, help="use only the first N scenes (0: all)")
        c.add_argument("--encoder", default=None, help="override the memory's recorded encoder")
        c.add_argument(
            "--exclude-own-log",
            action=argparse.BooleanOptionalAction,
            default=True,
            help="never retrieve rows of a query's own log (needs a log column in the memory)",
        )
        c.add_argument(
            "--dask", default=None, help="search a sharded memory on this Dask scheduler (or local:N)"
        )
        add_worker_memory(c)
        if name == "search":
            c.add_argument("--out", default=None, help="write ids, scores, trajectories to this .npz")
            c.add_argument("--show", type=int, default=5, help="queries to print")
        c.set_defaults(func=func)
