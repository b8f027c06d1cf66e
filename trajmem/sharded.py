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

The root, the shards and the source array may live on any fsspec file system: a local or
network path, or a URL (``file://``, ``memory://``, ``s3://``, ``gs://`` …, with
``storage_options`` for fsspec). On a URL, shards are saved by :mod:`trajmem.storage.fsspec_store`
(a complete version, then its pointer moved into place) and the manifest is written under a
temporary key and moved onto ``manifest.json``: a single-object operation on object stores, a
rename on disks. Every worker must reach the URL (``memory://`` is per process: use it only
without a client or with a threads-only cluster).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .encoders.portable import encoder_from_spec, encoder_spec
from .errors import (
    ConfigError,
    FingerprintMismatchError,
    InvalidKError,
    MetadataError,
    StorageError,
)
from .index.base import SearchParams
from .index.filters import check_exclusion_values
from .memory import PaddedResult, TrajectoryMemory
from .query import Query
from .result import SearchResult
from .storage import inspect
from .storage.fsspec_store import is_url
from .storage.locations import exists, join, read_text, write_text_atomic
from .storage.schema import MANIFEST, make_manifest, parse_manifest

#: the containers a shard can be saved in, by their file suffix
SHARD_FORMATS = {"zarr": ".zarr", "h5": ".h5"}


def _shard_name(i: int, shard_format: str = "zarr") -> str:
    return f"shard-{i:05d}{SHARD_FORMATS[shard_format]}"


def is_sharded(root: str | Path, storage_options: dict | None = None) -> bool:
    """Whether ``root`` holds a sharded memory (its manifest)."""
    return exists(join(root, MANIFEST), storage_options)


def _open_source(source: str, component: str | None, storage_options: dict | None):
    import zarr

    kw: dict[str, Any] = {"mode": "r"}
    if component:
        kw["path"] = component
    if is_url(source) and storage_options:
        kw["storage_options"] = storage_options
    if not exists(source, storage_options):
        raise StorageError(f"the source array {source!r} does not exist")
    try:
        return zarr.open_array(source, **kw)
    except Exception as exc:  # noqa: BLE001 - whatever zarr raises for a store that is no array
        raise StorageError(f"the source {source!r} is not a readable zarr array ({exc})") from None


# -- build -------------------------------------------------------------------------------------
def _metadata_digest(metadata: dict[str, np.ndarray] | None) -> str | None:
    """SHA-256 over a shard's metadata columns (names, dtypes and bytes), ``None`` for none."""
    import hashlib

    if not metadata:
        return None
    h = hashlib.sha256()
    for name in sorted(metadata):
        col = np.ascontiguousarray(metadata[name])
        h.update(f"{name}:{col.dtype.str}:{col.shape}".encode())
        h.update(col.tobytes())
    return h.hexdigest()


def shard_provenance(source: str, component: str | None, start: int, stop: int, traj: np.ndarray,
                     fingerprint: str, metadata: dict[str, np.ndarray] | None = None) -> dict:  # fmt: skip
    """What a shard was built from: the source's identity, the row range, the encoder and a
    SHA-256 of the source rows' float32 bytes (a shard of another source, or of rows that
    changed, differs here even where its row count and encoder match), and of its metadata
    columns where it has any."""
    import hashlib

    digest = hashlib.sha256(np.ascontiguousarray(traj, np.float32).tobytes()).hexdigest()
    meta = _metadata_digest(metadata)
    extra = {} if meta is None else {"metadata_sha256": meta}
    return extra | {
        "source": source,
        "component": component,
        "start": int(start),
        "stop": int(stop),
        "fingerprint": fingerprint,
        "rows_sha256": digest,
    }


def _provenance_path(out: str) -> str:
    return out.rstrip("/") + ".source.json"


def build_shard(
    source: str,
    component: str | None,
    start: int,
    stop: int,
    spec: dict,
    out: str,
    storage_options: dict | None = None,
    metadata: dict[str, np.ndarray] | None = None,
) -> dict:
    """Encode rows ``start:stop`` of the zarr array ``source`` and save them as shard ``out``
    (with ``metadata``, the columns of those rows), its provenance beside it
    (``<shard>.source.json``, written after the shard). Idempotent: a complete shard whose
    provenance matches (same source, rows, encoder, row and metadata digests) is kept; any
    other (stale, damaged, half-written by a killed worker) is rebuilt."""

    name = out.rstrip("/").rsplit("/", 1)[-1]
    arr = _open_source(source, component, storage_options)
    traj = np.asarray(arr[start:stop], dtype=np.float32)
    prov = shard_provenance(source, component, start, stop, traj, spec["fingerprint"], metadata)
    record = {"path": name, "start": start, "stop": stop, "rows_sha256": prov["rows_sha256"]}
    if exists(out, storage_options) and exists(_provenance_path(out), storage_options):
        try:
            info = inspect(out, storage_options=storage_options)
            had = json.loads(read_text(_provenance_path(out), storage_options))
            if had == prov and info.n == stop - start and info.fingerprint == spec["fingerprint"]:
                return record | {"n": info.n, "skipped": True}
        except Exception:  # noqa: BLE001 - a damaged or foreign shard is rebuilt below
            pass
    enc = encoder_from_spec(spec)
    mem = TrajectoryMemory.build(
        traj, enc, ids=np.arange(start, stop, dtype=np.int64), metadata=metadata, progress=False
    )
    # atomic: no shard or a complete one; a stale shard of this root is replaced on purpose
    mem.save(out, storage_options=storage_options, overwrite=True)
    write_text_atomic(_provenance_path(out), json.dumps(prov, indent=1), storage_options)
    return record | {"n": stop - start, "skipped": False}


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
    storage_options: dict | None = None,
    metadata: dict[str, Any] | None = None,
    shard_format: str = "zarr",
) -> BuildReport:
    """Build a sharded memory in ``root`` from the zarr array ``source`` (``(N, T, 2|3)``,
    optionally ``component`` inside a group), ``shard_rows`` rows per shard, on ``client``
    (a ``dask.distributed.Client``) or in this process. Ids are the global row numbers.
    ``metadata`` maps column names to ``(N,)`` arrays (``log``, ``source``, ``t`` …, as for
    :meth:`TrajectoryMemory.build`); each shard keeps the columns of its rows, so a sharded
    search excludes by them like a single memory. ``source`` and ``root`` are local paths or
    fsspec URLs (``storage_options`` for both). ``shard_format``: ``"zarr"`` (any file system;
    a worker streams a shard's keys above 256 MB into a spill file once) or ``"h5"`` (local
    roots: a worker maps each shard's keys in place, nothing copied)."""
    from ._validate import as_metadata

    if isinstance(shard_rows, bool) or not isinstance(shard_rows, int) or shard_rows < 1:
        raise ConfigError(f"shard_rows must be a positive integer, got {shard_rows!r}")
    if shard_format not in SHARD_FORMATS:
        raise ConfigError(f"shard_format must be one of {sorted(SHARD_FORMATS)}, got {shard_format!r}")
    if shard_format == "h5" and is_url(str(root)):
        raise ConfigError(
            f"shard_format 'h5' needs a local root (HDF5 files are mapped in place), got the URL "
            f"{str(root)!r}: use shard_format='zarr' on fsspec file systems"
        )
    source, root = str(source), str(root)
    arr = _open_source(source, component, storage_options)
    if arr.ndim != 3 or arr.shape[2] not in (2, 3):
        raise ConfigError(f"{source!r} must hold trajectories (N, T, 2|3), got shape {arr.shape}")
    n = int(arr.shape[0])
    meta = as_metadata(metadata, n) if metadata else {}
    if not is_url(root):
        Path(root).mkdir(parents=True, exist_ok=True)
    spec = encoder_spec(encoder)
    ranges = [(s, min(n, s + shard_rows)) for s in range(0, n, shard_rows)]
    args = [
        (source, component, s, e, spec, join(root, _shard_name(i, shard_format)))
        for i, (s, e) in enumerate(ranges)
    ]

    def cols(a: tuple) -> dict[str, np.ndarray] | None:
        return {c: v[a[2] : a[3]] for c, v in meta.items()} or None

    if client is None:
        results = [build_shard(*a, storage_options, cols(a)) for a in args]
    else:
        futures = [
            client.submit(
                build_shard,
                a[0],
                a[1],
                a[2],
                a[3],
                spec,  # inside each task, not scattered: scattered data dies with its workers
                a[5],
                storage_options,
                cols(a),
                # a fresh key per build: a rerun on the same client runs afresh instead of
                # replaying the result (or the error) of a build before it
                key=f"trajmem-shard-{a[5]}-{a[2]}-{uuid.uuid4().hex}",
                retries=2,
                pure=False,
            )
            for a in args
        ]
        results = client.gather(futures)
    info = inspect(join(root, results[0]["path"]), storage_options=storage_options)
    manifest = make_manifest(
        fingerprint=encoder.fingerprint,
        encoder=spec["config"],
        n=n,
        latent_shape=info.latent_shape,
        normalization=info.normalization,
        shards=results,
    )
    # written last: the memory exists from this instant
    write_text_atomic(join(root, MANIFEST), json.dumps(manifest, indent=1), storage_options)
    built = sum(not r["skipped"] for r in results)
    return BuildReport(shards=len(results), built=built, skipped=len(results) - built, rows=n)


# -- search ------------------------------------------------------------------------------------
_WORKER_CACHE: Any = None  # the shards this process holds: a byte-bounded LRU (zict), made on first use
#: Environment variable: the bytes of shards a process keeps loaded (default: half of a Dask
#: worker's ``memory_limit``; without one, no bound).
CACHE_ENV = "TRAJMEM_SHARD_CACHE_BYTES"


def shard_cache_budget() -> float:
    """The bytes of loaded shards this process keeps: ``$TRAJMEM_SHARD_CACHE_BYTES``, else half
    of the Dask worker's ``memory_limit`` it runs in, else unbounded (``inf``)."""
    text = os.environ.get(CACHE_ENV)
    if text:
        try:
            budget = int(float(text))
        except ValueError:
            raise ConfigError(f"{CACHE_ENV} must be a number of bytes, got {text!r}") from None
        if budget < 0:
            raise ConfigError(f"{CACHE_ENV} must be a number of bytes >= 0, got {text!r}")
        return float(budget)
    try:
        from distributed import get_worker

        limit = get_worker().memory_manager.memory_limit
    except (ImportError, ValueError, AttributeError):
        limit = None
    return float(limit) / 2 if limit else float("inf")


def _held_bytes(mem: Any) -> int:
    """What a loaded shard costs a worker between calls: its arrays held in memory. Arrays
    mapped from a file (HDF5 keys mapped in place, zarr keys streamed into a spill file) cost
    nothing there: every call on the shard drops their pages from the process again
    (:func:`_release`), and the process's resident memory is what a Dask worker's memory
    limit is enforced on (the nanny restarts a worker past 95 % of it)."""
    from .storage.random_access import file_mapped

    st = mem._store
    arrays = [st.keys, st.trajectories, st.ids, *st.metadata.values()]
    return int(sum(a.nbytes for a in arrays if not file_mapped(a)))


def _incoming_bytes(path: str, storage_options: dict | None) -> int:
    """What loading the shard at ``path`` will hold in memory, from its header alone: its
    trajectories and ids (metadata columns are small beside them), and its keys unless the load
    maps them (an HDF5 shard; a zarr shard on a local path above the spill threshold)."""
    from .storage.zarr_store import spills_by_default

    try:
        info = TrajectoryMemory.inspect(path, storage_options=storage_options)
    except StorageError:
        return 0  # the load itself names the problem
    mapped = info.container == "hdf5" or (not is_url(path) and spills_by_default(info.key_bytes))
    return int((0 if mapped else info.key_bytes) + info.n * (info.horizon * 3 * 4 + 8))


def _release(mem: Any) -> None:
    """Drop the pages a call read from the shard's file-mapped keys out of this process."""
    from .storage.random_access import release

    release(mem._store.keys)


def _make_room(cache: Any, incoming: int) -> None:
    """Evict least recently used shards until ``incoming`` more bytes fit the budget: the cache
    and the shard being loaded never hold more than the budget together."""
    budget = getattr(cache, "n", float("inf"))
    while len(cache) and getattr(cache, "total_weight", 0) + incoming > budget:
        cache.evict()


def _shard_cache() -> Any:
    """This process's cache of loaded shards: least recently used ones leave first once their
    bytes pass :func:`shard_cache_budget` (a shard bigger than the budget is used, not kept)."""
    global _WORKER_CACHE
    if _WORKER_CACHE is None:
        budget = shard_cache_budget()
        try:
            import zict  # comes with dask.distributed
        except ImportError:
            if budget != float("inf"):
                raise ConfigError(
                    f"{CACHE_ENV} bounds the shard cache with zict, which the 'dask' extra installs: "
                    "pip install trajmem[dask]"
                ) from None
            _WORKER_CACHE = {}  # no bound asked for: a plain cache
            return _WORKER_CACHE
        _WORKER_CACHE = zict.LRU(budget, {}, weight=lambda _k, mem: _held_bytes(mem))
    return _WORKER_CACHE


def _load_shard(path: str, fingerprint: str, storage_options: dict | None = None):
    """A shard, loaded once per worker process (keyed by its location and its root pointer,
    which names the current version: a rebuilt shard is loaded again)."""
    name, parent = path.rstrip("/").rsplit("/", 1)[-1], path.rstrip("/").rsplit("/", 1)[0]
    key: tuple[str, str | None]
    try:
        key = (path, _pointer_of(path, storage_options))
    except FileNotFoundError:
        if not exists(path, storage_options):
            raise StorageError(f"shard {name} of {parent} is missing") from None
        key = (path, None)
    except (OSError, UnicodeDecodeError):
        key = (path, None)  # no readable pointer: the load below names the problem
    cache = _shard_cache()
    try:
        mem = cache.get(key) if key[1] is not None else None
        if mem is None:
            _make_room(cache, _incoming_bytes(path, storage_options))
            mem = TrajectoryMemory.load(path, storage_options=storage_options)
            _release(mem)  # the load's checks read every key page
            for old in [k for k in cache if k[0] == path]:
                del cache[old]  # a rebuilt shard replaces its stale copy
            cache[key] = mem
    except StorageError as exc:
        raise StorageError(f"shard {name} of {parent} cannot be used: {exc}") from None
    if mem.fingerprint != fingerprint:
        raise FingerprintMismatchError(
            f"shard {name} of {parent} was built by encoder {mem.fingerprint}, but the manifest "
            f"names {fingerprint}: rebuild that shard with the memory's encoder"
        )
    return mem


def _pointer_of(path: str, storage_options: dict | None) -> str:
    """What names the shard's current version: a zarr shard's root ``zarr.json`` (its version
    and sequence number); an HDF5 shard's file identity (a save replaces the file, an append
    into its reserved room changes its size and time)."""
    if path.endswith(SHARD_FORMATS["h5"]) and not is_url(path):
        st = os.stat(path)
        return f"{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}"
    return read_text(join(path, "zarr.json"), storage_options)


def add_shard_index(
    path: str,
    fingerprint: str,
    spec: str,
    build: dict | None,
    storage_options: dict | None = None,
    directory: bool = False,
) -> str:
    """Attach index ``spec`` (built with ``build``) to the shard at ``path`` held by this worker;
    with ``directory`` its files are written beside a shard on a local path (and a saved copy
    over the same keys is loaded instead of rebuilt). Returns the shard's name."""
    mem = _load_shard(path, fingerprint, storage_options)
    if spec not in mem.indexes:
        try:
            mem.add_index(spec, directory=bool(directory) and not is_url(path), **(build or {}))
        finally:
            _release(mem)
    return path.rstrip("/").rsplit("/", 1)[-1]


def search_shard(
    path: str,
    fingerprint: str,
    start: int,
    q32: np.ndarray,
    k: int,
    exclude: dict[str, Any] | None,
    storage_options: dict | None = None,
    index: str = "flat",
    index_params: dict | None = None,
    params: SearchParams | dict | None = None,
    where: dict[str, Any] | None = None,
    directory: bool = False,
) -> PaddedResult:
    """One shard's top-``min(k, available)`` per query (:class:`~trajmem.memory.PaddedResult`,
    rows made global). An ``index`` other than ``"flat"`` was added by
    :meth:`ShardedMemory.add_index`; a worker that lost it (a restart) builds it again from
    ``index_params``, writing files only where ``add_index`` was asked to (``directory``)."""
    mem = _load_shard(path, fingerprint, storage_options)
    if index != "flat" and index not in mem.indexes:
        add_shard_index(path, fingerprint, index, index_params, storage_options, directory)
    try:
        res = mem.search_available(q32, k, exclude=exclude, where=where, index=index, params=params)
    finally:
        _release(mem)
    rows = np.where(res.rows >= 0, res.rows + start, -1)
    return replace(res, rows=rows)


def shard_column_values(
    path: str, fingerprint: str, columns: Sequence[str], storage_options: dict | None = None
) -> dict[str, np.ndarray]:
    """The sorted unique values of metadata ``columns`` of one shard (a column the shard lacks
    is left out)."""
    mem = _load_shard(path, fingerprint, storage_options)
    return {c: np.unique(mem.metadata[c]) for c in columns if c in mem.metadata}


class ShardedMemory:
    """The search side of a sharded memory; the same ``search`` API as a single memory."""

    def __init__(
        self,
        root: str | Path,
        manifest: dict[str, Any],
        client: Any = None,
        storage_options: dict | None = None,
    ) -> None:
        self.root = str(root)
        self.storage_options = storage_options
        self.manifest = manifest
        self.client = client
        self.fingerprint = manifest["fingerprint"]
        self.shards = manifest["shards"]
        self._latent: tuple[tuple[int, int], str] | None = None
        self._column_values: dict[str, np.ndarray] = {}
        self._indexes: dict[str, tuple[dict, bool]] = {}  # spec -> (build parameters, write files)

    @property
    def indexes(self) -> list[str]:
        """Names of the attached indexes, ``"flat"`` first (as :attr:`TrajectoryMemory.indexes`)."""
        return ["flat", *self._indexes]

    def add_index(self, spec: str, *, directory: bool = False, **params: Any) -> list[str]:
        """Attach index ``spec`` (``"reduced"``, ``"faiss:HNSW32"`` …, with its build
        ``params``) to every shard, built on the workers that hold them (in this process without
        a client) — an explicit step, as :meth:`TrajectoryMemory.add_index`. Index files are
        written beside the shards only with ``directory=True`` (local paths). Returns the shards'
        names."""
        if not isinstance(spec, str) or not spec or spec == "flat":
            raise ConfigError(f"spec must name an index other than 'flat', got {spec!r}")
        args = [(join(self.root, s["path"]), self.fingerprint, spec, dict(params)) for s in self.shards]
        names = self._on_shards(add_shard_index, args, self.storage_options, bool(directory))
        self._indexes[spec] = (dict(params), bool(directory))
        return names

    def __repr__(self) -> str:
        latent = self.manifest.get("latent_shape")
        shape = f", latent {latent[0]}x{latent[1]}" if latent else ""
        where = "local" if self.client is None else "on Dask"
        return (
            f"ShardedMemory({len(self):,} trajectories in {len(self.shards)} shards at {self.root!r}"
            f"{shape}, encoder {self.manifest.get('encoder', {}).get('class', '?')}, "
            f"fingerprint {str(self.fingerprint)[:12]}…, {where})"
        )

    def _on_shards(self, fn: Any, args: list[tuple], *extra: Any) -> list[Any]:
        """``fn(*a, *extra)`` for each shard's ``a``: in this process without a client, else on
        the worker each shard is pinned to (shard ``i`` on worker ``i mod W``, so every call
        finds the shard that worker already holds)."""
        if self.client is None:
            return [fn(*a, *extra) for a in args]
        workers = list(self.client.scheduler_info()["workers"])
        futs = [
            self.client.submit(
                fn, *a, *extra, pure=False, workers=[workers[i % len(workers)]], allow_other_workers=True
            )
            for i, a in enumerate(args)
        ]
        return self.client.gather(futs)

    def column_values(self, column: str) -> np.ndarray:
        """The sorted unique values of metadata ``column`` over every shard (cached; read on the
        workers that hold the shards)."""
        if column not in self._column_values:
            args = [(join(self.root, s["path"]), self.fingerprint, [column]) for s in self.shards]
            parts = self._on_shards(shard_column_values, args, self.storage_options)
            found = [p[column] for p in parts if column in p]
            if not found:
                raise MetadataError(
                    f"cannot exclude by {column!r}: the shards have no such metadata column "
                    f"(columns: {self.metadata_columns}; use 'ids' for memory ids)"
                )
            self._column_values[column] = np.unique(np.concatenate(found))
        return self._column_values[column]

    @classmethod
    def open(
        cls, root: str | Path, *, client: Any = None, storage_options: dict | None = None
    ) -> ShardedMemory:
        """Open the sharded memory at ``root`` (a local path or an fsspec URL)."""
        root = str(root) if is_url(str(root)) else str(Path(root))
        mpath = join(root, MANIFEST)
        if not exists(mpath, storage_options):
            raise StorageError(
                f"{root!r} has no {MANIFEST}: it is not a sharded memory, or its build did not "
                "finish (run the build again: it resumes where it stopped)"
            )
        manifest = parse_manifest(read_text(mpath, storage_options), repr(mpath))
        for s in manifest["shards"]:
            if not exists(join(root, s["path"]), storage_options):
                raise StorageError(f"shard {s['path']} named by {mpath!r} is missing")
        return cls(root, manifest, client, storage_options)

    def __len__(self) -> int:
        return int(self.manifest["n"])

    @property
    def metadata_columns(self) -> list[str]:
        """The metadata columns of the shards (read from shard 0's header; every shard of a
        build has the same ones)."""
        if not self.shards:
            return []
        info = inspect(join(self.root, self.shards[0]["path"]), storage_options=self.storage_options)
        return list(info.metadata_columns)

    def _shape_of_queries(self) -> tuple[tuple[int, int], str]:
        if self._latent is None and "latent_shape" in self.manifest:  # version 2: in the manifest
            ls = self.manifest["latent_shape"]
            self._latent = ((int(ls[0]), int(ls[1])), str(self.manifest["normalization"]))
        if self._latent is None:  # a version-1 manifest: shard 0's header says
            info = inspect(join(self.root, self.shards[0]["path"]), storage_options=self.storage_options)
            self._latent = (info.latent_shape, info.normalization)
        return self._latent

    def search(
        self,
        query: Query | object,
        k: int,
        *,
        exclude: dict[str, Any] | None = None,
        where: dict[str, Any] | None = None,
        fingerprint: str | None = None,
        unchecked: bool = False,
        index: str = "flat",
        params: SearchParams | dict | None = None,
        index_params: dict | None = None,
    ) -> SearchResult:
        """Top-``k`` over every shard, merged by (−score, id): the signature and result of
        :meth:`TrajectoryMemory.search` (:class:`~trajmem.MemoryLike`), metadata included.
        ``exclude`` and ``where`` as for a single memory. ``index="flat"`` is exact; another
        index must be attached first (:meth:`add_index`), ``params`` per call; scores stay
        canonical. ``index_params`` (older code) attaches the index on the fly, writing no files."""
        from ._validate import check_k
        from .query import query_keys

        latent_shape, norm = self._shape_of_queries()
        q32 = query_keys(  # the checks of a single memory's search, from the same function
            query,
            fingerprint=fingerprint,
            unchecked=unchecked,
            memory_fingerprint=self.fingerprint,
            latent_shape=latent_shape,
            normalization=norm,
        )
        k = check_k(k, len(self))
        if exclude is not None and not isinstance(exclude, dict):
            raise ConfigError(f"exclude must be a mapping, got {type(exclude).__name__}")
        check_exclusion_values(exclude, self.column_values)
        if index != "flat" and index not in self._indexes:
            if index_params is None:
                raise ConfigError(
                    f"index {index!r} is not attached to this sharded memory: call add_index({index!r}, ...) "
                    f"first (attached: {self.indexes})"
                )
            self._indexes[index] = (dict(index_params), False)
        build, directory = self._indexes.get(index, ({}, False))
        args = [
            (join(self.root, s["path"]), self.fingerprint, int(s["start"]), q32, int(k), exclude)
            for s in self.shards
        ]
        extra = (self.storage_options, index, build, params, where, directory)
        if self.client is not None:  # the queries travel once to every worker, not once a task
            qf = self.client.scatter(q32, broadcast=True, hash=False)
            args = [(a[0], a[1], a[2], qf, a[4], a[5]) for a in args]
        parts = self._on_shards(search_shard, args, *extra)
        return merge_topk(parts, int(k), self.fingerprint)


def merge_topk(parts: Sequence[PaddedResult], k: int, fingerprint: str) -> SearchResult:
    """Merge per-shard answers (:class:`~trajmem.memory.PaddedResult`, rows already global)
    into the global top-K by (−score, id), as one memory orders them. Padding entries (score
    −inf, id −1) never enter the result: too few real candidates for a query is an error."""
    ids = np.concatenate([p.ids for p in parts], axis=1)
    scores = np.concatenate([p.scores for p in parts], axis=1)
    traj = np.concatenate([p.trajectories for p in parts], axis=1)
    rows = np.concatenate([p.rows for p in parts], axis=1)
    real = np.sum([p.counts for p in parts], axis=0)
    if len(real) and real.min() < k:
        worst = int(real.argmin())
        raise InvalidKError(
            f"k={k} is outside 1..{int(real[worst])}: after exclusions query {worst} can return only "
            f"{int(real[worst])} rows"
        )
    pad = scores == -np.inf
    order = np.lexsort((np.where(pad, np.iinfo(np.int64).max, ids), pad, -scores.astype(np.float64)), axis=1)[
        :, :k
    ]
    b = np.arange(len(ids))[:, None]
    shared = set.intersection(*(set(p.metadata) for p in parts)) if parts else set()
    metadata = {c: np.concatenate([p.metadata[c] for p in parts], axis=1)[b, order] for c in sorted(shared)}
    return SearchResult(
        ids=ids[b, order],
        scores=scores[b, order],
        trajectories=traj[b, order],
        rows=rows[b, order],
        fingerprint=fingerprint,
        metadata=metadata,
    )
