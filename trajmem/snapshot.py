"""A memory's arrays as one immutable snapshot: validated on the way in, replaced whole on
append, so that a search reads one consistent snapshot throughout (also while rows are added)."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._validate import as_counts, as_float_array, as_ids, as_metadata, check_nonempty, readonly
from .errors import DtypeError, DuplicateIdError, MetadataError, ShapeError
from .index.filters import RowFilter, compile_exclude
from .keys import normalize


def canonical_keys(
    keys: object,
    n: int,
    horizon: int,
    latent_shape: tuple[int, int] | None,
    normalization: str,
    trusted: bool = False,
) -> tuple[np.ndarray, tuple[int, int]]:
    """Read-only unit float32 keys ``(n, T·D)`` and the latent shape ``(T, D)`` of ``keys``
    ``(n, T·D)`` or latents ``(n, T, D)`` for ``n`` trajectories of ``horizon`` poses.
    ``latent_shape`` defaults to ``(horizon, T·D / horizon)`` (``(1, T·D)`` where that does not
    divide). ``trusted``: keys already canonical (read from a verified file), used as they are,
    so a memory map stays a memory map."""
    if trusted:
        assert isinstance(keys, np.ndarray) and latent_shape is not None
        width = latent_shape[0] * latent_shape[1]
        if keys.shape != (n, width) or keys.dtype != np.float32:
            raise ShapeError(f"keys are {keys.dtype}{keys.shape}, expected float32 ({n}, {width})")
        arr = keys if isinstance(keys, np.memmap) else readonly(np.ascontiguousarray(keys))
        return arr, (int(latent_shape[0]), int(latent_shape[1]))
    raw = as_float_array(keys, "keys", None)  # float64 kept: normalised before the cast
    if raw.ndim == 3:
        latent_shape = latent_shape or (raw.shape[1], raw.shape[2])
    elif raw.ndim == 2:
        if latent_shape is None:
            d = raw.shape[1]
            latent_shape = (horizon, d // horizon) if d % horizon == 0 else (1, d)
    else:
        raise ShapeError(f"keys must have shape (N, T·D) or (N, T, D), got {raw.shape}")
    check_nonempty(raw, "keys")
    if len(raw) != n:
        raise ShapeError(f"keys have {len(raw)} rows but trajectories have {n}")
    shape = (int(latent_shape[0]), int(latent_shape[1]))
    return readonly(normalize(raw, normalization, shape, name="keys")), shape


class _Room:
    """An array with room to grow: ``base[:n]`` are the rows of the newest snapshot (each
    snapshot holds a read-only view of its rows), ``base[n:]`` is unused capacity. Appending
    writes into that capacity, so rows already in the memory are never copied again (capacity
    doubles when it runs out: an append is amortised O(new rows)); unused capacity is address
    space the kernel does not back with memory until it is written."""

    __slots__ = ("base", "n")

    def __init__(self, base: np.ndarray, n: int) -> None:
        self.base, self.n = base, n

    @staticmethod
    def extend(
        room: _Room | None, old: np.ndarray, new: np.ndarray, *, what: str = "rows"
    ) -> tuple[np.ndarray, _Room]:
        """``old`` followed by ``new``, as a read-only view into ``room`` when ``old`` is its
        newest view and the dtype still holds both (else into a new room). A new room for rows
        that lie in a memory map (a memory larger than RAM) is a spill file on disk
        (:mod:`trajmem.storage.spill`), not RAM: the rows are copied into it once, in bounded
        chunks, and later appends write into its capacity."""
        n, m = len(old), len(new)
        dtype = np.result_type(old.dtype, new.dtype)
        if (
            room is not None
            and room.n == n
            and room.base.dtype == dtype
            and n + m <= len(room.base)
            and (n == 0 or np.shares_memory(room.base[:1], old[:1]))
        ):
            room.base[n : n + m] = new
        else:
            shape = (max(2 * (n + m), 16), *old.shape[1:])
            if isinstance(old, np.memmap) or (room is not None and isinstance(room.base, np.memmap)):
                from .storage.spill import spill_array

                room = _Room(spill_array(shape, dtype, f"the memory's {what}"), n)
            else:
                room = _Room(np.empty(shape, dtype), n)
            for s in range(0, n, _COPY_ROWS):  # bounded chunks (old may be a memory map)
                room.base[s : min(s + _COPY_ROWS, n)] = old[s : s + _COPY_ROWS]
            room.base[n : n + m] = new
        room.n = n + m
        view = room.base[: n + m]
        view.setflags(write=False)
        return view, room


_COPY_ROWS = 1 << 16


@dataclass(frozen=True, eq=False)
class Snapshot:
    """One immutable snapshot of a memory's arrays; searches read one snapshot throughout."""

    keys: np.ndarray
    trajectories: np.ndarray
    ids: np.ndarray
    metadata: dict[str, np.ndarray]
    counts: np.ndarray | None
    _codes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _rooms: dict[str, _Room] = field(default_factory=dict)  # shared with the snapshots after it
    _gather: list[np.ndarray] = field(default_factory=list)

    def gather_keys(self) -> np.ndarray:
        """The keys to gather re-scored rows from: the keys themselves, or for keys in a
        memory-mapped file a twin map of it advised for random access
        (:mod:`trajmem.storage.random_access`); decided once per snapshot."""
        with self._lock:
            if not self._gather:
                from .storage.random_access import random_access

                self._gather.append(random_access(self.keys))
            return self._gather[0]

    def codes(self, column: str) -> tuple[np.ndarray, np.ndarray]:
        """(sorted unique values, ``(N,)`` int64 codes) of a metadata column, cached."""
        with self._lock:
            if column not in self._codes:
                uniq, inv = np.unique(self.metadata[column], return_inverse=True)
                self._codes[column] = (uniq, inv.astype(np.int64).reshape(-1))
            return self._codes[column]

    def row_filter(
        self, exclude: Mapping[str, Any] | None, batch: int, where: Mapping[str, Any] | None = None
    ) -> RowFilter | None:
        return compile_exclude(
            exclude, ids=self.ids, metadata=self.metadata, codes=self.codes, batch=batch, where=where
        )

    @classmethod
    def of(
        cls,
        keys: np.ndarray,
        trajectories: np.ndarray,
        *,
        ids: object,
        metadata: Mapping[str, Any] | None,
        counts: object,
    ) -> Snapshot:
        """A snapshot of validated keys ``(N, T·D)`` and trajectories ``(N, T, 3)``, with ids
        (default ``0..N-1``), metadata columns and counts checked here."""
        n = len(trajectories)
        return cls(
            keys=keys,
            trajectories=readonly(trajectories),
            ids=readonly(np.arange(n, dtype=np.int64) if ids is None else as_ids(ids, n)),
            metadata=as_metadata(metadata, n),
            counts=as_counts(counts, n),
        )

    def appended(
        self,
        new_keys: np.ndarray,
        traj: np.ndarray,
        *,
        ids: object,
        metadata: Mapping[str, Any] | None,
        counts: object,
    ) -> Snapshot:
        """A new snapshot with rows appended (validated keys and trajectories). Default ids
        continue after the largest; metadata columns and counts must match the snapshot's."""
        old, n = self, len(traj)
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
        # default ids cannot clash
        clash = np.zeros(0, np.int64) if ids is None else np.intersect1d(old.ids, new_ids)
        if len(clash):
            raise DuplicateIdError(
                f"{len(clash)} new id(s) are already in the memory, e.g. {clash[:5].tolist()}"
            )
        meta = as_metadata(metadata, n)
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
        new_counts = as_counts(counts, n)
        for c, v in old.metadata.items():
            if (v.dtype.kind == "U") != (meta[c].dtype.kind == "U"):
                raise MetadataError(
                    f"metadata column {c!r} is {v.dtype} in the memory but {meta[c].dtype} in the new rows"
                )
        rooms = dict(old._rooms)

        def grown(name: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
            view, rooms[name] = _Room.extend(rooms.get(name), a, b, what=name)
            return view

        return Snapshot(
            keys=grown("keys", old.keys, new_keys),
            trajectories=grown("trajectories", old.trajectories, traj),
            ids=grown("ids", old.ids, new_ids),
            metadata={c: grown(f"meta/{c}", v, meta[c]) for c, v in old.metadata.items()},
            counts=None
            if old.counts is None or new_counts is None
            else grown("counts", old.counts, new_counts),
            _rooms=rooms,
        )
