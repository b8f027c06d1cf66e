"""TrajectoryMemory: recorded trajectories, their retrieval keys, and exact search.

The memory is an immutable snapshot of its arrays (replaced whole by :meth:`add`) and the
search façade over its indexes: every index proposes shortlists, the memory re-scores them
canonically (docs/conventions.md). Construction, indexes, exclusions and storage live in their
own modules: :mod:`trajmem.index.registry`, :mod:`trajmem.index.filters`, :mod:`trajmem.storage`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import persistence
from ._validate import as_ids, as_metadata, check_finite, check_k
from .encoders.base import Encoder, encode_batched, encode_keys
from .errors import (
    ConfigError,
    FingerprintMismatchError,
    MissingFingerprintError,
    ShapeError,
)
from .index.attached import AttachedIndexes
from .index.base import FlatParams, Index, SearchParams, as_params
from .index.canonical import canonical_topk
from .index.filters import RowFilter, check_exclusion_values
from .keys import check_normalization, normalize
from .query import Query, query_keys
from .result import PaddedResult, SearchResult
from .snapshot import Snapshot, canonical_keys
from .trajectory import as_trajectories, exact_dedup

if TYPE_CHECKING:
    from .storage import Info, Origin


class TrajectoryMemory:
    """A fixed memory of recorded trajectories ``(N, T, 3)`` and their unit keys ``(N, T·D)``.

    Build it with :meth:`build` (from trajectories and an encoder), :meth:`from_keys` (keys
    made elsewhere) or :meth:`load`. :meth:`search` returns the exact top-K by cosine with
    canonical scores. Searches are safe from many threads at once, also while :meth:`add` runs.
    """

    _normalization: str
    _latent_shape: tuple[int, int]
    _fingerprint: str
    _encoder_config: dict[str, Any] | None
    _lock: threading.Lock
    _origin: Origin | None  # where this memory lives on disk
    _origins: dict[Path | str, Origin]  # every local path it was loaded from or saved to
    _indexes: AttachedIndexes
    _store: Snapshot

    def __init__(self, *_: object, **__: object) -> None:
        raise TypeError(
            "build a TrajectoryMemory with TrajectoryMemory.build(trajectories, encoder), "
            ".from_keys(keys, trajectories, fingerprint=...) or .load(path)"
        )

    @classmethod
    def _create(
        cls,
        keys: object,
        trajectories: object,
        *,
        fingerprint: str,
        latent_shape: tuple[int, int] | None,
        normalization: str,
        ids: object,
        metadata: Mapping[str, Any] | None,
        counts: object,
        encoder_config: Mapping[str, Any] | None,
        trusted: bool = False,
    ) -> TrajectoryMemory:
        """The one constructor. ``trusted``: keys already canonical (read from a verified
        file) and used as they are, so a memory map stays a memory map; otherwise ``keys``
        ``(N, T·D)`` or latents ``(N, T, D)`` are validated and (re-)normalised."""
        if not isinstance(fingerprint, str) or not fingerprint:
            raise MissingFingerprintError(
                f"a memory needs the fingerprint of the encoder that made its keys, got {fingerprint!r}"
            )
        normalization = check_normalization(normalization)
        traj = as_trajectories(trajectories)
        key_arr, latent_shape = canonical_keys(
            keys, len(traj), traj.shape[1], latent_shape, normalization, trusted
        )
        self = object.__new__(cls)
        self._normalization = normalization
        self._latent_shape = (int(latent_shape[0]), int(latent_shape[1]))
        self._fingerprint = str(fingerprint)
        self._encoder_config = None if encoder_config is None else dict(encoder_config)
        self._lock = threading.Lock()
        self._origin = None  # set by save/load: where this memory lives on disk
        self._origins = {}  # every local path it was loaded from or saved to: its version there
        self._indexes = AttachedIndexes()
        self._store = Snapshot.of(key_arr, traj, ids=ids, metadata=metadata, counts=counts)
        return self

    @classmethod
    def from_keys(
        cls,
        keys: object,
        trajectories: object,
        *,
        fingerprint: str,
        latent_shape: tuple[int, int] | None = None,
        normalization: str = "flat",
        ids: object = None,
        metadata: Mapping[str, Any] | None = None,
        counts: object = None,
        encoder_config: Mapping[str, Any] | None = None,
    ) -> TrajectoryMemory:
        """A memory from keys or latents made elsewhere (another machine, a GPU job).

        ``keys`` is ``(N, T·D)`` or latents ``(N, T, D)``; both are (re-)normalised with
        ``normalization`` (zero-norm rows are refused). ``latent_shape`` defaults to
        ``(T, T·D / T)`` with T from the trajectories. ``fingerprint`` is the encoder's.
        """
        return cls._create(
            keys,
            trajectories,
            fingerprint=fingerprint,
            latent_shape=latent_shape,
            normalization=normalization,
            ids=ids,
            metadata=metadata,
            counts=counts,
            encoder_config=encoder_config,
        )

    @classmethod
    def build(
        cls,
        trajectories: object,
        encoder: Encoder,
        *,
        ids: object = None,
        metadata: Mapping[str, Any] | None = None,
        dedup: str | None = None,
        batch_size: int = 8192,
        progress: bool = True,
    ) -> TrajectoryMemory:
        """Encode ``(N, T, 3|2)`` trajectories with ``encoder`` and build a memory.

        ``dedup="exact"`` stores identical trajectories once, with ``counts`` of how many rows
        each kept row stands for (the ids and metadata of the first occurrence are kept).
        Shows a progress bar over encoding batches unless ``progress=False``.
        """
        traj = as_trajectories(trajectories)
        n = len(traj)
        ids_arr = None if ids is None else as_ids(ids, n)
        meta = as_metadata(metadata, n)
        counts = None
        if dedup is not None:
            if dedup != "exact":
                raise ConfigError(f"dedup must be None or 'exact', got {dedup!r}")
            keep, counts = exact_dedup(traj)
            traj = traj[keep]
            ids_arr = keep.astype(np.int64) if ids_arr is None else ids_arr[keep]
            meta = {c: v[keep] for c, v in meta.items()}
        keys, latent_shape = encode_keys(encoder, traj, batch_size, progress)
        return cls._create(
            keys,
            traj,
            fingerprint=encoder.fingerprint,
            latent_shape=latent_shape,
            normalization=encoder.normalization,
            ids=ids_arr,
            metadata=meta,
            counts=counts,
            encoder_config=encoder.config(),
        )

    def add(
        self,
        trajectories: object,
        encoder: Encoder,
        *,
        ids: object = None,
        metadata: Mapping[str, Any] | None = None,
        batch_size: int = 8192,
        progress: bool = True,
    ) -> None:
        """Encode and append rows. The encoder must be the memory's (same fingerprint)."""
        if encoder.fingerprint != self._fingerprint:
            raise FingerprintMismatchError(
                f"cannot add rows encoded by {encoder.fingerprint} to a memory built by {self._fingerprint}"
            )
        traj = as_trajectories(trajectories, horizon=self.horizon)
        latents = encode_batched(encoder, traj, batch_size, progress)
        self.add_keys(latents, traj, fingerprint=encoder.fingerprint, ids=ids, metadata=metadata)

    def add_keys(
        self,
        keys: object,
        trajectories: object,
        *,
        fingerprint: str,
        ids: object = None,
        metadata: Mapping[str, Any] | None = None,
        counts: object = None,
    ) -> None:
        """Append rows whose keys (or latents) were made elsewhere.

        Default ids continue after the largest id in the memory. Metadata must have the same
        columns as the memory's; counts are required exactly when the memory has counts.
        """
        if fingerprint != self._fingerprint:
            raise FingerprintMismatchError(
                f"cannot add keys of encoder {fingerprint!r} to a memory built by {self._fingerprint}"
            )
        traj = as_trajectories(trajectories, horizon=self.horizon)
        n = len(traj)
        new_keys = normalize(keys, self._normalization, self._latent_shape, name="keys")
        if len(new_keys) != n:
            raise ShapeError(f"keys have {len(new_keys)} rows but trajectories have {n}")
        with self._lock:
            self._store = self._store.appended(new_keys, traj, ids=ids, metadata=metadata, counts=counts)

    # -- properties ---------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._store.ids)

    def __repr__(self) -> str:
        return (
            f"TrajectoryMemory(n={len(self)}, latent_shape={self._latent_shape}, "
            f"normalization={self._normalization!r}, fingerprint={self._fingerprint[:19]}…)"
        )

    @property
    def fingerprint(self) -> str:
        return self._fingerprint

    @property
    def normalization(self) -> str:
        return self._normalization

    @property
    def latent_shape(self) -> tuple[int, int]:
        return self._latent_shape

    @property
    def dim(self) -> int:
        return self._latent_shape[0] * self._latent_shape[1]

    @property
    def horizon(self) -> int:
        return self._store.trajectories.shape[1]

    @property
    def encoder_config(self) -> dict[str, Any] | None:
        return None if self._encoder_config is None else dict(self._encoder_config)

    @property
    def keys(self) -> np.ndarray:
        """``(N, T·D)`` float32 unit keys (read-only)."""
        return self._store.keys

    @property
    def trajectories(self) -> np.ndarray:
        return self._store.trajectories

    @property
    def ids(self) -> np.ndarray:
        return self._store.ids

    @property
    def metadata(self) -> dict[str, np.ndarray]:
        return dict(self._store.metadata)

    @property
    def counts(self) -> np.ndarray | None:
        return self._store.counts

    # -- persistence --------------------------------------------------------------------
    def save(
        self,
        path: str | Path,
        *,
        reserve: int | None = None,
        storage_options: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        """Save to ``path`` (``.h5``/``.hdf5``: HDF5; ``.zarr``: zarr v3), atomically.

        Saving again to a file this memory was loaded from or saved to (any of them: the memory
        remembers every path and the version it last read or wrote there, so a backup copy
        saved elsewhere changes nothing), after :meth:`add`, appends the new rows without
        rewriting the existing keys. ``reserve`` (HDF5) is the room, in rows, kept for such
        appends (sparse on disk; default ``n/4 + 1024``). A path that holds another memory, or
        this one changed by another writer since it was loaded or saved, raises
        :class:`~trajmem.errors.ConcurrentWriteError` unless ``overwrite=True`` (see
        :func:`trajmem.storage.save`; saves hold a writer lock). ``path`` may also be an fsspec
        URL of a zarr store (``memory://…/m.zarr``, ``s3://bucket/m.zarr``; ``storage_options``
        go to fsspec), always written whole.
        """
        with self._lock:
            new = persistence.save_memory(
                self, path, self._origins, reserve=reserve, storage_options=storage_options,
                overwrite=overwrite,
            )  # fmt: skip
            self._origin = new
            if new is not None:
                self._origins[new.path] = new

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        mmap: bool | None = None,
        verify: bool = True,
        storage_options: dict[str, Any] | None = None,
    ) -> TrajectoryMemory:
        """Load a memory saved by :meth:`save`, checking format, version, shapes and (unless
        ``verify=False``) every block checksum. ``mmap`` maps the keys instead of reading them
        into memory: HDF5 in place (its default), zarr through an unlinked spill file the keys
        stream into chunk by chunk (its default above 256 MB of keys). ``path`` may be an fsspec
        URL of a zarr store."""
        record, origin = persistence.load_record(
            path, mmap=mmap, verify=verify, storage_options=storage_options
        )
        mem = persistence.check_loaded(
            lambda: cls._create(
                record.keys, record.trajectories, fingerprint=record.fingerprint,
                latent_shape=record.latent_shape, normalization=record.normalization, ids=record.ids,
                metadata=record.metadata, counts=record.counts, encoder_config=record.encoder_config,
                trusted=True,
            ),
            path,
        )  # fmt: skip
        mem._origin = origin
        mem._origins = {} if origin is None else {origin.path: origin}
        return mem

    @staticmethod
    def inspect(path: str | Path, *, storage_options: dict[str, Any] | None = None) -> Info:
        """The header of a saved memory (:class:`trajmem.storage.Info`); no array is read."""
        from .storage import inspect

        return inspect(path, storage_options=storage_options)

    # -- indexes ------------------------------------------------------------------------
    def add_index(
        self,
        spec: str,
        *,
        name: str | None = None,
        directory: str | Path | bool | None = None,
        **params: Any,
    ) -> Index:
        """Build an index over the current keys and attach it under ``name`` (default ``spec``).

        ``spec`` and its build ``params``: see :mod:`trajmem.index.registry` (``"reduced"``,
        ``"faiss:<factory string>"``, ``"torch"``, ``"torch:bfloat16"``,
        ``"torch:bfloat16-pca"``, ``"torch:reduced"``). Search with
        ``mem.search(q, k, index=name)``; results are re-scored canonically.

        Reduced and FAISS index files are written only when asked: ``directory=True`` beside
        the memory's file (``<file>.indexes/``), ``directory=PATH`` there, or later
        :meth:`save_index`. A saved copy built over the same keys with the same parameters is
        loaded instead of rebuilt (from ``directory``, or by default from beside the file;
        ``directory=False``: never); files are bound to the checksum of the keys, so a stale
        one is rebuilt (and, where writing was asked, replaced).
        """
        from .index.registry import check_spec, persists

        spec = check_spec(spec)
        load_from = save_to = None
        if persists(spec) and directory is not False:
            load_from = self._index_directory(directory)
            save_to = load_from if directory is not None else None
        return self._indexes.add(
            spec, self._store.keys, name=name, load_from=load_from, save_to=save_to, params=params
        )

    def save_index(self, name: str, directory: str | Path | None = None) -> Path:
        """Write the attached index ``name`` beside the memory's file (``<file>.indexes/``) or
        to ``directory``; returns the folder. Only reduced and FAISS indexes have files."""
        from .index.base import capabilities

        spec = self._indexes.spec_of(name)
        if not capabilities(self.index(name)).persists:
            raise ConfigError(f"index {name!r} ({spec}) has no file form: it is rebuilt on load")
        folder = self._index_directory(True if directory is None else directory)
        assert folder is not None
        return self._indexes.save(name, self._store.keys, folder)

    def drop_index(self, name: str) -> None:
        """Detach the index ``name`` (its saved copy, if any, stays beside the file)."""
        self._indexes.drop(name)

    def _index_directory(self, directory: str | Path | bool | None) -> Path | None:
        if directory is False:
            return None
        if directory is None or directory is True:
            if self._origin is None:
                if directory is True:
                    raise ConfigError("this memory has no file yet: save it first or pass directory=PATH")
                return None
            from .index.files import default_directory

            return default_directory(self._origin.path)
        return Path(directory)

    @property
    def indexes(self) -> list[str]:
        """Names of the attached indexes, ``"flat"`` first."""
        return self._indexes.names()

    def index(self, name: str) -> Index:
        """The index attached under ``name`` (see :meth:`add_index`)."""
        return self._indexes.get(name, self._store.keys, None)

    # -- search -------------------------------------------------------------------------
    def query_keys(
        self, query: Query | object, *, fingerprint: str | None = None, unchecked: bool = False
    ) -> np.ndarray:
        """The unit float32 keys ``(B, T·D)`` of a query, after the fingerprint check."""
        return query_keys(
            query,
            fingerprint=fingerprint,
            unchecked=unchecked,
            memory_fingerprint=self._fingerprint,
            latent_shape=self._latent_shape,
            normalization=self._normalization,
        )

    def search(
        self,
        query: Query | object,
        k: int,
        *,
        exclude: Mapping[str, Any] | None = None,
        where: Mapping[str, Any] | None = None,
        fingerprint: str | None = None,
        unchecked: bool = False,
        chunk_rows: int | None = None,
        index: str = "flat",
        params: SearchParams | Mapping[str, Any] | None = None,
    ) -> SearchResult:
        """Exact top-``k`` candidates of each query by cosine, canonical scores.

        ``query``: a :class:`Query`, or latents/keys with ``fingerprint=`` (or
        ``unchecked=True``), as numpy arrays or torch tensors (a tensor query gets a result of
        tensors on its device: :meth:`SearchResult.to_torch`). ``exclude`` maps ``"ids"`` to
        memory ids no query may return (one array for all, or a sequence of B arrays), and a
        metadata column to a value (one for all, or ``(B,)``) whose rows a query may not
        return: ``{"log": query_logs}`` keeps every scene from retrieving its own log. ``k``
        must be in ``1..available``. ``index`` names an index added with :meth:`add_index`
        (default ``"flat"``, exact); ``params`` its per-call :class:`~trajmem.index.SearchParams`
        (``FlatParams(chunk_rows=)`` for the exact index: the rows scored at once, results never
        depend on it; ``IVFParams(nprobe=)``, ``HNSWParams(ef_search=)``,
        ``SearchParams(alpha=)``; a mapping of their fields is converted). ``chunk_rows=`` is
        a shortcut for ``params=FlatParams(chunk_rows=...)``.
        """
        device = _tensor_device(query)
        if device is not None:
            query = query.detach().cpu().numpy()  # type: ignore[union-attr]  # a torch tensor
        store = self._store
        q32 = self.query_keys(query, fingerprint=fingerprint, unchecked=unchecked)
        b, n = len(q32), len(store.ids)
        row_filter = store.row_filter(exclude, b, where)
        check_exclusion_values(exclude, lambda c: store.codes(c)[0])
        k = check_k(k, n) if row_filter is None else row_filter.check_k(k, n, b)
        if chunk_rows is not None:  # a shortcut for params=FlatParams(chunk_rows=...)
            if (
                isinstance(chunk_rows, bool)
                or not isinstance(chunk_rows, (int, np.integer))
                or chunk_rows < 1
            ):
                raise ConfigError(f"chunk_rows must be a positive integer, got {chunk_rows!r}")
            if index != "flat":
                raise ConfigError(
                    f"chunk_rows is a parameter of the exact (flat) index; index {index!r} takes "
                    "its own params"
                )
            if params is not None:
                raise ConfigError("give chunk_rows= or params=FlatParams(chunk_rows=...), not both")
            params = FlatParams(chunk_rows=int(chunk_rows))
        res = self._search_keys(store, q32, k, row_filter, index, None, params)
        return res if device is None else res.to_torch(device)

    def _search_keys(
        self,
        store: Snapshot,
        q32: np.ndarray,
        k: int,
        row_filter: RowFilter | None,
        index: str = "flat",
        chunk_rows: int | None = None,
        params: SearchParams | Mapping[str, Any] | None = None,
    ) -> SearchResult:
        """The search proper, on validated unit queries ``(B, d)`` and a ``k`` every query can
        reach after ``row_filter``."""
        idx = self._indexes.get(index, store.keys, chunk_rows)
        shortlists = idx.shortlists(q32, k, row_filter=row_filter, params=as_params(idx, index, params))
        rows, scores = canonical_topk(store.gather_keys(), shortlists, q32.astype(np.float64), store.ids, k)
        return SearchResult(
            ids=store.ids[rows],
            scores=scores,
            trajectories=store.trajectories[rows],
            rows=rows,
            fingerprint=self._fingerprint,
            metadata={c: v[rows] for c, v in store.metadata.items()},
            counts=None if store.counts is None else store.counts[rows],
        )

    def search_available(
        self,
        keys: np.ndarray,
        k: int,
        *,
        exclude: Mapping[str, Any] | None = None,
        where: Mapping[str, Any] | None = None,
        index: str = "flat",
        params: SearchParams | Mapping[str, Any] | None = None,
    ) -> PaddedResult:
        """Each query's top-``min(k, available)`` for unit float32 query ``keys (B, T·D)``
        already checked against this memory's fingerprint (as :meth:`query_keys` makes them):
        for callers that merge partial answers, such as the shards of a sharded memory, where
        one part may hold fewer than ``k`` rows a query may return."""
        store = self._store
        q32 = np.ascontiguousarray(keys, dtype=np.float32)
        if q32.ndim != 2 or q32.shape[1] != self.dim:
            raise ShapeError(f"keys must have shape (B, {self.dim}), got {q32.shape}")
        check_finite(q32, "keys")
        norms = np.linalg.norm(q32, axis=1)
        off = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
        if len(off):  # a key that is not unit would rank by a score that is not a cosine
            raise ShapeError(
                f"keys must be unit rows (as query_keys makes them); row {int(off[0])} has norm "
                f"{float(norms[off[0]]):.6g}"
            )
        b, n = len(q32), len(store.ids)
        row_filter = store.row_filter(exclude, b, where)
        avail = np.full(b, n) if row_filter is None else row_filter.available(n, b)
        kk = np.minimum(int(k), avail).astype(np.int64)
        width = int(kk.max(initial=0))
        t = store.trajectories.shape[1]
        ids = np.full((b, width), -1, np.int64)
        scores = np.full((b, width), -np.inf, np.float32)
        rows = np.full((b, width), -1, np.int64)
        traj = np.zeros((b, width, t, 3), np.float32)
        for v in np.unique(kk[kk > 0]):
            sel = np.flatnonzero(kk == v)
            sub = None if row_filter is None else row_filter.subset(sel)
            res = self._search_keys(store, q32[sel], int(v), sub, index=index, params=params)
            ids[sel, :v], scores[sel, :v], rows[sel, :v], traj[sel, :v] = (
                res.ids,
                res.scores,
                res.rows,
                res.trajectories,
            )
        real = rows >= 0
        meta = {}
        for c, col in store.metadata.items():
            picked = col[np.where(real, rows, 0)] if len(col) else np.zeros(rows.shape, col.dtype)
            meta[c] = np.where(real, picked, np.zeros((), picked.dtype))
        return PaddedResult(ids=ids, scores=scores, rows=rows, trajectories=traj, counts=kk, metadata=meta)


def _tensor_device(query: object) -> Any:
    """The device of a torch tensor query (``None`` for anything else), without importing torch."""
    mod = type(query).__module__
    if mod.startswith("torch") and hasattr(query, "device") and hasattr(query, "detach"):
        return query.device
    return None
