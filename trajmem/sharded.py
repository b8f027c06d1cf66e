"""Sharded memories, built and searched on Dask (``dask.distributed``; the ``dask`` extra).

A sharded memory is a directory: one trajmem memory per shard in the zarr container
(``shard-00000.zarr`` …, each saved atomically by :mod:`trajmem.storage`), and
``manifest.json``, written last and atomically, listing the shards, their row ranges, the
encoder fingerprint and the format version. A reader never sees a half-built memory: without
the manifest there is no memory; with it, every shard it names was complete when it was written.

Build: from a chunked trajectory array (a zarr array ``(N, T, C)``), one task per row range
encodes its rows (the encoder travels as its configuration and weights; the worker rebuilds it
and checks the fingerprint) and saves its shard. A task whose shard already exists, complete and
made by the same encoder over the same rows, does nothing: retried or duplicated tasks never
duplicate or lose rows, and a build that was interrupted resumes where it stopped.

Search: every shard computes its exact top-K on the worker that holds it (shards are pinned to
workers and cached there); the client merges them by (−score, id), the order of a single
memory. Scores are canonical (float64 re-score of the stored keys), so the merged result equals
the single-memory result exactly, ids and scores.

Shard paths are local (or network-mounted) file-system paths: the zarr container's atomic
save relies on rename and hard links, which object stores do not offer.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import (
    ConfigError,
    FingerprintMismatchError,
    InvalidKError,
    MissingFingerprintError,
    StorageError,
)
from .query import Query
from .result import SearchResult

FORMAT = "trajmem-sharded"
VERSION = 1
MANIFEST = "manifest.json"


# -- the encoder as it travels to workers -----------------------------------------------------
def encoder_spec(encoder: Any) -> dict[str, Any]:
    """The encoder as plain data: its configuration and (for learned ones) its weights."""
    weights = getattr(encoder, "encoder_weights", None)
    return {
        "config": encoder.config(),
        "weights": None if weights is None else {k: np.asarray(v) for k, v in weights().items()},
        "fingerprint": encoder.fingerprint,
    }


def encoder_from_spec(spec: dict[str, Any]) -> Any:
    """Rebuild the encoder on a worker and check that it is the one the client meant."""
    from .encoders import from_config

    cfg = dict(spec["config"])
    if spec.get("weights") is not None:
        from .encoders.transformer import TrajectoryEncoder, TrajectoryEncoderConfig

        model_cfg = {k: v for k, v in cfg.items() if k not in ("class", "version", "checkpoint")}
        enc = TrajectoryEncoder.from_weights(TrajectoryEncoderConfig.from_json(model_cfg), spec["weights"])
    else:
        enc = from_config(cfg)
    if enc.fingerprint != spec["fingerprint"]:
        raise FingerprintMismatchError(
            f"the encoder rebuilt on this worker has fingerprint {enc.fingerprint}, not the client's "
            f"{spec['fingerprint']}: versions of trajmem or torch differ between client and worker"
        )
    return enc


def _shard_name(i: int) -> str:
    return f"shard-{i:05d}.zarr"


# -- build -------------------------------------------------------------------------------------
def build_shard(source: str, component: str | None, start: int, stop: int, spec: dict, out: str) -> dict:
    """Encode rows ``start:stop`` of the zarr array ``source`` and save them as shard ``out``
    (idempotent: an existing complete shard of the same rows and encoder is kept)."""
    from .memory import TrajectoryMemory
    from .storage import inspect

    path = Path(out)
    if path.exists():
        try:
            info = inspect(path)
            if info.n == stop - start and info.fingerprint == spec["fingerprint"]:
                return {"path": path.name, "start": start, "stop": stop, "n": info.n, "skipped": True}
        except Exception:  # noqa: BLE001 - a damaged or foreign shard is rebuilt below
            pass
    import zarr

    arr = (
        zarr.open_array(source, mode="r", path=component) if component else zarr.open_array(source, mode="r")
    )
    traj = np.asarray(arr[start:stop], dtype=np.float32)
    enc = encoder_from_spec(spec)
    mem = TrajectoryMemory.build(traj, enc, ids=np.arange(start, stop, dtype=np.int64), progress=False)
    mem.save(path)  # atomic: a crash leaves no shard or a complete one
    return {"path": path.name, "start": start, "stop": stop, "n": stop - start, "skipped": False}


@dataclass(frozen=True)
class BuildReport:
    shards: int
    built: int
    skipped: int
    rows: int


def build_sharded(
    source: str | Path,
    encoder: Any,
    root: str | Path,
    *,
    shard_rows: int = 100_000,
    client: Any = None,
    component: str | None = None,
) -> BuildReport:
    """Build a sharded memory in ``root`` from the zarr array ``source`` (``(N, T, 2|3)``,
    optionally ``component`` inside a group), ``shard_rows`` rows per shard, on ``client``
    (a ``dask.distributed.Client``) or in this process. Ids are the global row numbers."""
    import zarr

    if isinstance(shard_rows, bool) or not isinstance(shard_rows, int) or shard_rows < 1:
        raise ConfigError(f"shard_rows must be a positive integer, got {shard_rows!r}")
    arr = (
        zarr.open_array(str(source), mode="r", path=component)
        if component
        else zarr.open_array(str(source), mode="r")
    )
    if arr.ndim != 3 or arr.shape[2] not in (2, 3):
        raise ConfigError(f"{str(source)!r} must hold trajectories (N, T, 2|3), got shape {arr.shape}")
    n = int(arr.shape[0])
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    spec = encoder_spec(encoder)
    ranges = [(s, min(n, s + shard_rows)) for s in range(0, n, shard_rows)]
    args = [
        (str(source), component, s, e, spec, str(root / _shard_name(i))) for i, (s, e) in enumerate(ranges)
    ]
    if client is None:
        results = [build_shard(*a) for a in args]
    else:
        spec_f = client.scatter(spec, broadcast=True, hash=False)
        futures = [
            client.submit(
                build_shard,
                a[0],
                a[1],
                a[2],
                a[3],
                spec_f,
                a[5],
                key=f"trajmem-shard-{a[5]}-{a[2]}",
                retries=2,
                pure=False,
            )
            for a in args
        ]
        results = client.gather(futures)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "fingerprint": encoder.fingerprint,
        "encoder": spec["config"],
        "n": n,
        "shards": [{"path": r["path"], "start": r["start"], "stop": r["stop"]} for r in results],
    }
    tmp = root / f".{MANIFEST}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(manifest, indent=1))
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, root / MANIFEST)  # written last: the memory exists from this instant
    built = sum(not r["skipped"] for r in results)
    return BuildReport(shards=len(results), built=built, skipped=len(results) - built, rows=n)


# -- search ------------------------------------------------------------------------------------
_WORKER_CACHE: dict[tuple[str, float], Any] = {}


def _load_shard(path: str, fingerprint: str):
    """A shard, loaded once per worker process (keyed by path and modification time)."""
    from .memory import TrajectoryMemory

    p = Path(path)
    if not p.exists():
        raise StorageError(f"shard {p.name} of {p.parent} is missing")
    key = (str(p), (p / "zarr.json").stat().st_mtime if (p / "zarr.json").exists() else 0.0)
    mem = _WORKER_CACHE.get(key)
    if mem is None:
        try:
            mem = TrajectoryMemory.load(p)
        except StorageError as exc:
            raise StorageError(f"shard {p.name} of {p.parent} cannot be used: {exc}") from None
        _WORKER_CACHE[key] = mem
    if mem.fingerprint != fingerprint:
        raise FingerprintMismatchError(
            f"shard {p.name} of {p.parent} was built by encoder {mem.fingerprint}, but the manifest "
            f"names {fingerprint}: rebuild that shard with the memory's encoder"
        )
    return mem


def search_shard(path: str, fingerprint: str, start: int, q32: np.ndarray, k: int, exclude_ids: Any) -> tuple:
    """One shard's exact top-``min(k, n)``: ``(ids, scores, trajectories, global rows)``."""
    mem = _load_shard(path, fingerprint)
    excl = None
    avail = len(mem)
    if exclude_ids is not None:
        excl = {"ids": exclude_ids}
        avail -= int(np.isin(mem.ids, exclude_ids).sum())
    kk = min(k, avail)
    if kk == 0:
        b = len(q32)
        t = mem.horizon
        return (
            np.empty((b, 0), np.int64),
            np.empty((b, 0), np.float32),
            np.empty((b, 0, t, 3), np.float32),
            np.empty((b, 0), np.int64),
        )
    res = mem.search(q32, kk, unchecked=True, exclude=excl)
    return res.ids, res.scores, res.trajectories, res.rows + start


class ShardedMemory:
    """The search side of a sharded memory; the same ``search`` API as a single memory."""

    def __init__(self, root: str | Path, manifest: dict[str, Any], client: Any = None) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.client = client
        self.fingerprint = manifest["fingerprint"]
        self.shards = manifest["shards"]
        self._latent = None

    @classmethod
    def open(cls, root: str | Path, *, client: Any = None) -> ShardedMemory:
        root = Path(root)
        mpath = root / MANIFEST
        if not mpath.exists():
            raise StorageError(
                f"{str(root)!r} has no {MANIFEST}: it is not a sharded memory, or its build did not "
                "finish (run the build again: it resumes where it stopped)"
            )
        try:
            manifest = json.loads(mpath.read_text())
        except ValueError as exc:
            raise StorageError(f"{str(mpath)!r} is not valid JSON ({exc})") from None
        if manifest.get("format") != FORMAT:
            raise StorageError(f"{str(mpath)!r} is not a trajmem sharded-memory manifest")
        if int(manifest.get("version", -1)) != VERSION:
            raise StorageError(f"{str(mpath)!r}: manifest version {manifest.get('version')} is not {VERSION}")
        for s in manifest["shards"]:
            if not (root / s["path"]).exists():
                raise StorageError(f"shard {s['path']} named by {str(mpath)!r} is missing")
        return cls(root, manifest, client)

    def __len__(self) -> int:
        return int(self.manifest["n"])

    def _shape_of_queries(self) -> tuple[tuple[int, int], str]:
        if self._latent is None:
            from .storage import inspect

            info = inspect(self.root / self.shards[0]["path"])
            self._latent = (info.latent_shape, info.normalization)
        return self._latent

    def search(
        self,
        query: Query | object,
        k: int,
        *,
        exclude: dict[str, Any] | None = None,
        fingerprint: str | None = None,
        unchecked: bool = False,
    ) -> SearchResult:
        """Exact top-``k`` over every shard, merged by (−score, id). ``exclude`` supports
        ``{"ids": ...}`` (one array for all queries)."""
        from .keys import normalize

        if isinstance(query, Query):
            fp, lat = query.fingerprint, query.latents
        else:
            if fingerprint is None and not unchecked:
                raise MissingFingerprintError("a bare array query needs fingerprint= (or unchecked=True)")
            fp, lat = fingerprint, np.asarray(query)
        if fp is not None and fp != self.fingerprint:
            raise FingerprintMismatchError(
                f"the query was made by encoder {fp} but the sharded memory by {self.fingerprint}"
            )
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= len(self):
            raise InvalidKError(f"k={k!r} is outside 1..len(memory) = 1..{len(self)}")
        if exclude is not None and set(exclude) - {"ids"}:
            raise ConfigError(f"a sharded memory excludes by 'ids' only, got {sorted(exclude)}")
        excl_ids = None if exclude is None else np.asarray(exclude["ids"], np.int64)
        latent_shape, norm = self._shape_of_queries()
        lat = np.asarray(lat, np.float32)
        if lat.ndim == 1 or (lat.ndim == 2 and lat.shape == tuple(latent_shape)):
            lat = lat[None]
        q32 = normalize(lat, norm, tuple(latent_shape), name="query")
        args = [
            (str(self.root / s["path"]), self.fingerprint, int(s["start"]), q32, int(k), excl_ids)
            for s in self.shards
        ]
        if self.client is None:
            parts = [search_shard(*a) for a in args]
        else:
            workers = list(self.client.scheduler_info()["workers"])
            qf = self.client.scatter(q32, broadcast=True, hash=False)
            futs = [
                self.client.submit(
                    search_shard,
                    a[0],
                    a[1],
                    a[2],
                    qf,
                    a[4],
                    a[5],
                    pure=False,
                    workers=[workers[i % len(workers)]],
                    allow_other_workers=True,
                )
                for i, a in enumerate(args)
            ]
            parts = self.client.gather(futs)
        return merge_topk(parts, int(k), self.fingerprint)


def merge_topk(parts: Sequence[tuple], k: int, fingerprint: str) -> SearchResult:
    """Merge per-shard top-K lists ``(ids, scores, trajectories, rows)`` into the global top-K
    by (−score, id), as one memory orders them."""
    ids = np.concatenate([p[0] for p in parts], axis=1)
    scores = np.concatenate([p[1] for p in parts], axis=1)
    traj = np.concatenate([p[2] for p in parts], axis=1)
    rows = np.concatenate([p[3] for p in parts], axis=1)
    if ids.shape[1] < k:
        raise InvalidKError(f"only {ids.shape[1]} candidates remain after exclusions, fewer than k={k}")
    order = np.lexsort((ids, -scores.astype(np.float64)), axis=1)[:, :k]
    b = np.arange(len(ids))[:, None]
    return SearchResult(
        ids=ids[b, order],
        scores=scores[b, order],
        trajectories=traj[b, order],
        rows=rows[b, order],
        fingerprint=fingerprint,
    )
