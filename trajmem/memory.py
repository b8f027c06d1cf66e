"""TrajectoryMemory: recorded trajectories, their retrieval keys, and exact search."""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ._validate import as_float_array, as_ids, check_finite, check_nonempty
from .encoders.base import Encoder
from .errors import (
    ConfigError,
    DtypeError,
    DuplicateIdError,
    FingerprintMismatchError,
    InvalidKError,
    MetadataError,
    MissingFingerprintError,
    ShapeError,
)
from .index.base import RowFilter
from .index.canonical import canonical_topk
from .index.flat import FlatIndex
from .keys import check_normalization, normalize
from .query import Query, query_keys
from .result import SearchResult
from .trajectory import as_trajectories

_ID_EXCLUDE_KEYS = ("id", "ids")


@dataclass(frozen=True, eq=False)
class _Store:
    """One immutable snapshot of a memory's arrays; searches read one snapshot throughout."""

    keys: np.ndarray
    trajectories: np.ndarray
    ids: np.ndarray
    metadata: dict[str, np.ndarray]
    counts: np.ndarray | None
    _codes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def codes(self, column: str) -> tuple[np.ndarray, np.ndarray]:
        """(sorted unique values, ``(N,)`` int64 codes) of a metadata column, cached."""
        with self._lock:
            if column not in self._codes:
                uniq, inv = np.unique(self.metadata[column], return_inverse=True)
                self._codes[column] = (uniq, inv.astype(np.int64).reshape(-1))
            return self._codes[column]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _check_params(idx: Any, name: str, params: Mapping[str, Any] | None) -> dict[str, Any]:
    """Per-call search parameters, checked against what index ``name`` takes."""
    import inspect

    if params is None:
        return {}
    if not isinstance(params, Mapping):
        raise ConfigError(f"params must be a mapping of search parameters, got {type(params).__name__}")
    sig = inspect.signature(idx.shortlists).parameters
    takes = sorted(p for p, v in sig.items() if v.kind == v.KEYWORD_ONLY and p != "row_filter")
    bogus = sorted(set(params) - set(takes))
    if bogus:
        raise ConfigError(f"index {name!r} takes no search parameter {bogus}; it takes {takes or 'none'}")
    return dict(params)


def _as_metadata(metadata: Mapping[str, Any] | None, n: int) -> dict[str, np.ndarray]:
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise MetadataError(
            f"metadata must be a mapping of column name to (N,) array, got {type(metadata).__name__}"
        )
    out: dict[str, np.ndarray] = {}
    for name, col in metadata.items():
        if not isinstance(name, str) or not name or name in _ID_EXCLUDE_KEYS:
            raise MetadataError(
                f"metadata column names must be non-empty strings other than 'id'/'ids', got {name!r}"
            )
        try:
            arr = np.asarray(col)
        except Exception as exc:  # ragged lists and the like
            raise MetadataError(f"metadata column {name!r} is not one value per row ({exc})") from None
        if arr.dtype == object:
            odd = [v for v in arr.reshape(-1) if not isinstance(v, (str, bytes, np.str_, np.bytes_))]
            if odd:  # str(None) would be stored as the string "None"
                raise MetadataError(
                    f"metadata column {name!r} holds objects that are not strings, e.g. {odd[0]!r}"
                )
            arr = arr.astype(str)
        if arr.dtype.kind == "S":
            arr = arr.astype(str)
        if arr.dtype.kind not in "biufU":
            raise MetadataError(
                f"metadata column {name!r} must be numbers, booleans or strings, got dtype {arr.dtype}"
            )
        if arr.shape != (n,):
            raise ShapeError(f"metadata column {name!r} must have shape ({n},), got shape {arr.shape}")
        if arr.dtype.kind == "f":
            check_finite(arr, f"metadata column {name!r}")
        out[name] = _readonly(np.ascontiguousarray(arr))
    return out


def _as_counts(counts: object, n: int) -> np.ndarray | None:
    if counts is None:
        return None
    arr = np.asarray(counts)
    if arr.shape != (n,) or arr.dtype.kind not in "iu":
        raise ShapeError(f"counts must be ({n},) integers, got shape {arr.shape} dtype {arr.dtype}")
    if n and arr.min() < 1:
        raise ConfigError(f"counts must be at least 1, got {int(arr.min())}")
    return _readonly(arr.astype(np.int64))


def _as_k(k: object) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise InvalidKError(f"k must be an integer, got {k!r}")
    return int(k)


def _exact_dedup(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-occurrence rows of distinct trajectories (sorted) and how many each stands for."""
    flat = np.ascontiguousarray(traj.reshape(len(traj), -1) + np.float32(0.0))  # -0.0 -> 0.0
    _, first, inverse, counts = np.unique(
        flat, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    order = np.argsort(first)
    return first[order], counts[order].astype(np.int64)


class TrajectoryMemory:
    """A fixed memory of recorded trajectories ``(N, T, 3)`` and their unit keys ``(N, T·D)``.

    Build it with :meth:`build` (from trajectories and an encoder) or :meth:`from_keys` (keys
    made elsewhere). :meth:`search` returns the exact top-K by cosine with canonical scores.
    Searches are safe from many threads at once, also while :meth:`add` runs.
    """

    def __init__(
        self,
        keys: np.ndarray,
        trajectories: np.ndarray,
        *,
        fingerprint: str,
        latent_shape: tuple[int, int] | None = None,
        normalization: str = "flat",
        ids: object = None,
        metadata: Mapping[str, Any] | None = None,
        counts: object = None,
        encoder_config: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(fingerprint, str) or not fingerprint:
            raise MissingFingerprintError(
                f"a memory needs the fingerprint of the encoder that made its keys, got {fingerprint!r}"
            )
        self._normalization = check_normalization(normalization)
        traj = as_trajectories(trajectories)
        n, horizon = traj.shape[:2]
        raw = as_float_array(keys, "keys", None)  # float64 kept: normalised before the float32 cast
        if raw.ndim == 3:
            latent_shape = latent_shape or (raw.shape[1], raw.shape[2])
        elif raw.ndim == 2:
            if latent_shape is None:
                d = raw.shape[1]
                latent_shape = (horizon, d // horizon) if d % horizon == 0 else (1, d)
        else:
            raise ShapeError(f"keys must have shape (N, T·D) or (N, T, D), got {raw.shape}")
        check_nonempty(raw, "keys")
        latent_shape = (int(latent_shape[0]), int(latent_shape[1]))
        if len(raw) != n:
            raise ShapeError(f"keys have {len(raw)} rows but trajectories have {n}")
        self._latent_shape = latent_shape
        self._fingerprint = fingerprint
        self._encoder_config = None if encoder_config is None else dict(encoder_config)
        key_arr = normalize(raw, self._normalization, latent_shape, name="keys")
        ids_arr = np.arange(n, dtype=np.int64) if ids is None else as_ids(ids, n)
        self._lock = threading.Lock()
        self._origin = None  # set by save/load: where this memory lives on disk
        self._indexes: dict[str, tuple[Any, int]] = {}
        self._store = _Store(
            keys=_readonly(key_arr),
            trajectories=_readonly(traj),
            ids=_readonly(ids_arr),
            metadata=_as_metadata(metadata, n),
            counts=_as_counts(counts, n),
        )

    # -- construction -------------------------------------------------------------------
    @classmethod
    def _from_trusted(
        cls,
        *,
        keys: np.ndarray,
        trajectories: np.ndarray,
        ids: np.ndarray,
        metadata: dict[str, np.ndarray],
        counts: np.ndarray | None,
        fingerprint: str,
        latent_shape: tuple[int, int],
        normalization: str,
        encoder_config: Mapping[str, Any] | None,
    ) -> TrajectoryMemory:
        """A memory around arrays that are already canonical (read from a verified file):
        keys are used as they are (a memory map stays a memory map)."""
        n = len(ids)
        if keys.shape != (n, latent_shape[0] * latent_shape[1]) or keys.dtype != np.float32:
            raise ShapeError(
                f"keys are {keys.dtype}{keys.shape}, "
                f"expected float32 ({n}, {latent_shape[0] * latent_shape[1]})"
            )
        self = cls.__new__(cls)
        self._normalization = check_normalization(normalization)
        self._latent_shape = (int(latent_shape[0]), int(latent_shape[1]))
        self._fingerprint = str(fingerprint)
        self._encoder_config = None if encoder_config is None else dict(encoder_config)
        self._lock = threading.Lock()
        self._origin = None
        self._indexes = {}
        traj = as_trajectories(trajectories)
        if len(traj) != n:
            raise ShapeError(f"{len(traj)} trajectories for {n} ids")
        if not isinstance(keys, np.memmap):
            keys = _readonly(np.ascontiguousarray(keys))
        self._store = _Store(
            keys=keys,
            trajectories=_readonly(traj),
            ids=_readonly(as_ids(ids, n)),
            metadata=_as_metadata(metadata, n),
            counts=_as_counts(counts, n),
        )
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
        return cls(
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
        meta = _as_metadata(metadata, n)
        counts = None
        if dedup is not None:
            if dedup != "exact":
                raise ConfigError(f"dedup must be None or 'exact', got {dedup!r}")
            keep, counts = _exact_dedup(traj)
            traj = traj[keep]
            ids_arr = keep.astype(np.int64) if ids_arr is None else ids_arr[keep]
            meta = {c: v[keep] for c, v in meta.items()}
        latents = _encode_batched(encoder, traj, batch_size, progress)
        return cls(
            latents,
            traj,
            fingerprint=encoder.fingerprint,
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
        latents = _encode_batched(encoder, traj, batch_size, progress)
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
            old = self._store
            if ids is None:
                first = int(old.ids.max()) + 1
                if first + n - 1 > np.iinfo(np.int64).max:
                    raise DtypeError(
                        f"the memory's largest id is {first - 1}: {n} more ids after it would not fit in "
                        "int64; pass ids= for the new rows"
                    )
                new_ids = np.arange(n, dtype=np.int64) + first
            else:
                new_ids = as_ids(ids, n)
            clash = np.intersect1d(old.ids, new_ids)
            if len(clash):
                raise DuplicateIdError(
                    f"{len(clash)} new id(s) are already in the memory, e.g. {clash[:5].tolist()}"
                )
            meta = _as_metadata(metadata, n)
            if set(meta) != set(old.metadata):
                raise MetadataError(
                    f"appended rows must have the memory's metadata columns {sorted(old.metadata)}, "
                    f"got {sorted(meta)}"
                )
            if (counts is None) != (old.counts is None):
                raise MetadataError(
                    "counts must be given exactly when the memory has duplicate counts "
                    f"(memory has counts: {old.counts is not None})"
                )
            new_counts = _as_counts(counts, n)
            merged_meta = {}
            for c, v in old.metadata.items():
                if (v.dtype.kind == "U") != (meta[c].dtype.kind == "U"):
                    raise MetadataError(
                        f"metadata column {c!r} is {v.dtype} in the memory "
                        f"but {meta[c].dtype} in the new rows"
                    )
                merged_meta[c] = _readonly(np.concatenate([v, meta[c]]))
            self._store = _Store(
                keys=_readonly(np.concatenate([old.keys, new_keys])),
                trajectories=_readonly(np.concatenate([old.trajectories, traj])),
                ids=_readonly(np.concatenate([old.ids, new_ids])),
                metadata=merged_meta,
                counts=None if old.counts is None else _readonly(np.concatenate([old.counts, new_counts])),
            )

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

        Saving again to the file this memory was loaded from or saved to, after :meth:`add`,
        appends the new rows without rewriting the existing keys. ``reserve`` (HDF5) is the
        room, in rows, kept for such appends (sparse on disk; default ``n/4 + 1024``).
        A path that holds another memory, or this one changed by another writer since it was
        loaded or saved, raises :class:`~trajmem.errors.ConcurrentWriteError` unless
        ``overwrite=True`` (see :func:`trajmem.storage.save`; saves hold a writer lock).
        ``path`` may also be an fsspec URL of a zarr store (``memory://…/m.zarr``,
        ``s3://bucket/m.zarr``; ``storage_options`` go to fsspec), always written whole.
        """
        from .storage import save

        with self._lock:
            self._origin = save(
                self, path, reserve=reserve, storage_options=storage_options, overwrite=overwrite
            )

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
        ``verify=False``) every block checksum. ``mmap`` (HDF5 only; its default) maps the keys
        instead of reading them into memory. ``path`` may be an fsspec URL of a zarr store."""
        from .storage import load

        return load(path, mmap=mmap, verify=verify, storage_options=storage_options)

    @staticmethod
    def inspect(path: str | Path, *, storage_options: dict[str, Any] | None = None):
        """The header of a saved memory (:class:`trajmem.storage.Info`); no array is read."""
        from .storage import inspect

        return inspect(path, storage_options=storage_options)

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

    # -- indexes ------------------------------------------------------------------------
    def add_index(
        self, spec: str, *, name: str | None = None, directory: str | Path | bool | None = None, **params: Any
    ):
        """Build an index over the current keys and attach it under ``name`` (default ``spec``).

        ``spec``: ``"reduced"`` (PCA projection; ``dim=``/``alpha=`` or chosen from
        ``target_recall=`` at build time, see :meth:`ReducedIndex.build`), ``"faiss:<factory
        string>"`` (``alpha=``), or ``"torch"`` (``device=``, ``precision="float32"|"bfloat16"``,
        ``alpha=``, ``dim=`` for bf16 coordinates in a principal basis, ``reduced=True`` or a
        dict of reduced-index parameters; see :class:`~trajmem.index.torch_index.TorchIndex`). Search with
        ``mem.search(q, k, index=name)``; results are re-scored canonically.

        Reduced and FAISS indexes are saved beside the memory's file (``<file>.indexes/``,
        or ``directory=``; ``directory=False``: never), bound to the checksum of the keys: a
        saved index built over the same keys with the same parameters is loaded instead of
        rebuilt, and a stale one is rebuilt and replaced.
        """
        store = self._store
        name = spec if name is None else str(name)
        if name == "flat":
            raise ConfigError("'flat' is the built-in exact index; give the new index another name")
        folder = self._index_directory(directory, spec)
        digest = None
        idx = None
        if folder is not None:
            from .index.files import keys_digest, load_index

            digest = keys_digest(store.keys)
            idx = load_index(folder, spec, digest, params)
        if idx is None:
            idx = self._build_index(spec, store, params)
            if folder is not None:
                from .index.files import save_index

                save_index(folder, spec, idx, digest, params)
        self._indexes[name] = (idx, len(store.ids))
        return idx

    def _index_directory(self, directory: str | Path | bool | None, spec: str) -> Path | None:
        if directory is False or spec == "torch" or spec.startswith("torch:"):
            return None
        if directory is None or directory is True:
            if self._origin is None:
                if directory is True:
                    raise ConfigError("this memory has no file yet: save it first or pass directory=PATH")
                return None
            from .index.files import default_directory

            return default_directory(self._origin.path)
        return Path(directory)

    def _build_index(self, spec: str, store: _Store, params: dict[str, Any]):
        if spec == "reduced":
            from .index.reduced import ReducedIndex

            return ReducedIndex.build(store.keys, **params)
        if isinstance(spec, str) and spec.startswith("faiss:"):
            from .index.faiss_index import FaissIndex

            return FaissIndex.build(store.keys, spec[len("faiss:") :], **params)
        if spec == "torch":
            from .index.reduced import ReducedIndex
            from .index.torch_index import TorchIndex

            params = dict(params)
            red = params.pop("reduced", None)
            if red is not None and red is not False:
                red = ReducedIndex.build(store.keys, **({} if red is True else dict(red)))
            else:
                red = None
            return TorchIndex(
                store.keys,
                store.ids,
                reduced=red,
                fingerprint=self._fingerprint,
                normalization=self._normalization,
                latent_shape=self._latent_shape,
                **params,
            )
        raise ConfigError(
            f"unknown index {spec!r}: use 'flat', 'reduced', 'torch' or 'faiss:<factory string>'"
        )

    @property
    def indexes(self) -> list[str]:
        return ["flat", *self._indexes]

    def index(self, name: str):
        """The index attached under ``name`` (see :meth:`add_index`)."""
        return self._index(name, self._store, None)

    def _index(self, name: str, store: _Store, chunk_rows: int | None):
        if name == "flat":
            return FlatIndex(store.keys, chunk_rows=chunk_rows)
        if name not in self._indexes:
            raise ConfigError(
                f"no index {name!r} on this memory (have {self.indexes}); add it with add_index"
            )
        idx, n = self._indexes[name]
        if n != len(store.ids):
            raise ConfigError(
                f"index {name!r} was built over {n} rows but the memory now has {len(store.ids)}: "
                "it is stale, rebuild it with add_index"
            )
        return idx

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
        fingerprint: str | None = None,
        unchecked: bool = False,
        chunk_rows: int | None = None,
        index: str = "flat",
        params: Mapping[str, Any] | None = None,
    ) -> SearchResult:
        """Exact top-``k`` candidates of each query by cosine, canonical scores.

        ``query``: a :class:`Query`, or latents/keys with ``fingerprint=`` (or
        ``unchecked=True``). ``exclude`` maps ``"ids"`` to memory ids no query may return
        (one array for all, or a sequence of B arrays), and a metadata column to a value
        (one for all, or ``(B,)``) whose rows a query may not return: ``{"log": query_logs}``
        keeps every scene from retrieving its own log. ``k`` must be in ``1..available``.
        ``chunk_rows`` bounds the rows scored at once (results never depend on it). ``index``
        names an index added with :meth:`add_index` (default ``"flat"``, exact); ``params`` are
        its per-call parameters (``alpha``, ``nprobe``, ``ef_search``).
        """
        store = self._store
        q32 = self.query_keys(query, fingerprint=fingerprint, unchecked=unchecked)
        b = len(q32)
        k = _as_k(k)
        n = len(store.ids)
        row_filter = self._row_filter(store, exclude, b)
        if row_filter is None:
            if not 1 <= k <= n:
                raise InvalidKError(f"k={k} is outside 1..len(memory) = 1..{n}")
        else:
            avail = row_filter.available(n, b)
            worst = int(avail.argmin())
            if k < 1 or k > avail[worst]:
                raise InvalidKError(
                    f"k={k} is outside 1..{int(avail[worst])}: after exclusions query {worst} "
                    f"can return only {int(avail[worst])} of the memory's {n} rows"
                )
        if chunk_rows is not None and (
            isinstance(chunk_rows, bool) or not isinstance(chunk_rows, (int, np.integer)) or chunk_rows < 1
        ):
            raise ConfigError(f"chunk_rows must be a positive integer, got {chunk_rows!r}")
        return self._search_keys(store, q32, k, row_filter, index, chunk_rows, params)

    def _search_keys(
        self,
        store: _Store,
        q32: np.ndarray,
        k: int,
        row_filter: RowFilter | None,
        index: str = "flat",
        chunk_rows: int | None = None,
        params: Mapping[str, Any] | None = None,
    ) -> SearchResult:
        """The search proper, on validated unit queries ``(B, d)`` and a ``k`` every query can
        reach after ``row_filter``."""
        idx = self._index(index, store, chunk_rows)
        shortlists = idx.shortlists(q32, k, row_filter=row_filter, **_check_params(idx, index, params))
        rows, scores = canonical_topk(store.keys, shortlists, q32.astype(np.float64), store.ids, k)
        return SearchResult(
            ids=store.ids[rows],
            scores=scores,
            trajectories=store.trajectories[rows],
            rows=rows,
            fingerprint=self._fingerprint,
            metadata={c: v[rows] for c, v in store.metadata.items()},
            counts=None if store.counts is None else store.counts[rows],
        )

    def _search_padded(
        self,
        q32: np.ndarray,
        k: int,
        exclude: Mapping[str, Any] | None = None,
        index: str = "flat",
        params: Mapping[str, Any] | None = None,
    ) -> tuple[SearchResult, np.ndarray]:
        """Each query's top-``min(k, available)`` for unit keys ``q32 (B, d)`` (no fingerprint
        check: for callers that checked it, such as the shards of a sharded memory).

        Returns the result padded to ``max_b kk_b`` columns (padding: id −1, score −inf,
        row −1, zero trajectory) and ``kk (B,)``, the number of real candidates per query.
        """
        store = self._store
        q32 = np.ascontiguousarray(q32, dtype=np.float32)
        b, n = len(q32), len(store.ids)
        row_filter = self._row_filter(store, exclude, b)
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
        return SearchResult(
            ids=ids, scores=scores, trajectories=traj, rows=rows, fingerprint=self._fingerprint
        ), kk

    def _row_filter(self, store: _Store, exclude: Mapping[str, Any] | None, b: int) -> RowFilter | None:
        if exclude is None or len(exclude) == 0:
            return None
        if not isinstance(exclude, Mapping):
            raise MetadataError(f"exclude must be a mapping, got {type(exclude).__name__}")
        columns: list[tuple[np.ndarray, np.ndarray]] = []
        rows: tuple[np.ndarray | None, ...] | None = None
        for name, value in exclude.items():
            if name in _ID_EXCLUDE_KEYS:
                rows = self._excluded_rows(store, value, b)
                continue
            if name not in store.metadata:
                raise MetadataError(
                    f"cannot exclude by {name!r}: the memory has no such metadata column "
                    f"(columns: {sorted(store.metadata)}; use 'ids' for memory ids)"
                )
            col = store.metadata[name]
            vals = np.asarray(value)
            if vals.ndim == 0:
                vals = np.repeat(vals[None], b)
            if vals.shape != (b,):
                raise ShapeError(
                    f"exclude[{name!r}] must be one value or one per query ({b},), got shape {vals.shape}"
                )
            if vals.dtype == object or vals.dtype.kind not in "biufUS":
                raise MetadataError(
                    f"exclude[{name!r}] must hold numbers, booleans or strings like the column, got "
                    f"{value!r:.80}"
                )
            if (col.dtype.kind == "U") != (vals.dtype.kind in "US"):
                raise MetadataError(
                    f"exclude[{name!r}] values of dtype {vals.dtype} cannot match column dtype {col.dtype}"
                )
            uniq, codes = store.codes(name)
            vals = vals.astype(uniq.dtype) if vals.dtype.kind in "US" else vals
            pos = np.clip(np.searchsorted(uniq, vals), 0, len(uniq) - 1)
            qcodes = np.where(uniq[pos] == vals, pos, -1).astype(np.int64)
            columns.append((codes, qcodes))
        return RowFilter(columns=tuple(columns), rows=rows)

    @staticmethod
    def _excluded_rows(store: _Store, value: object, b: int) -> tuple[np.ndarray | None, ...]:
        per_query = (
            isinstance(value, Sequence)
            and not isinstance(value, str)
            and len(value) == b
            and all(np.ndim(v) == 1 for v in value)
        )
        lists = list(value) if per_query else [value] * b
        order = np.argsort(store.ids)
        sorted_ids = store.ids[order]
        out: list[np.ndarray | None] = []
        for v in lists:
            arr = np.asarray(v)
            if arr.ndim == 0:
                arr = arr[None]
            if arr.ndim != 1 or (len(arr) and arr.dtype.kind not in "iu"):
                raise MetadataError(
                    "exclude['ids'] must be integer memory ids (one array, or one per query), "
                    f"got {arr!r:.80}"
                )
            pos = np.clip(np.searchsorted(sorted_ids, arr), 0, len(sorted_ids) - 1)
            hit = sorted_ids[pos] == arr if len(arr) else np.zeros(0, bool)
            out.append(np.unique(order[pos[hit]]))
        return tuple(out)


def _encode_batched(encoder: Encoder, traj: np.ndarray, batch_size: int, progress: bool) -> np.ndarray:
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")
    parts = []
    with tqdm(total=len(traj), desc="encoding", unit="traj", disable=not progress, leave=False) as bar:
        for start in range(0, len(traj), batch_size):
            lat = np.asarray(encoder.encode(traj[start : start + batch_size]), dtype=np.float32)
            if lat.ndim != 3 or len(lat) != len(traj[start : start + batch_size]):
                raise ShapeError(f"the encoder must return latents (N, T, D), got shape {lat.shape}")
            parts.append(lat)
            bar.update(len(lat))
    return np.concatenate(parts)
