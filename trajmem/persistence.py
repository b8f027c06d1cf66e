"""Saving and loading a memory: the persistence half of :class:`~trajmem.TrajectoryMemory`.

The memory hands storage a plain :class:`~trajmem.storage.MemoryRecord` and the origin it was
loaded from or last saved to; storage never touches a memory (docs/design/persistence.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from .errors import StorageError

if TYPE_CHECKING:
    from .storage import Info, MemoryRecord

M = TypeVar("M", bound="PersistentMemory")

#: encoders a load rebuilds from the header alone to check the keys against (no weights needed)
REBUILDABLE = ("trajmem.encoders.FourierEncoder", "trajmem.encoders.CoordinateEncoder")
#: rows re-encoded on load, and how far a re-encoded key may lie from the stored one
CLAIM_SAMPLE_ROWS = 64
CLAIM_TOLERANCE = 1e-4


def _check_encoder_claim(mem: Any, where: str) -> None:
    """What the header says made the keys, checked on every load where the encoder can be rebuilt
    from the header alone: its fingerprint must be the header's, and re-encoding an even sample
    of the stored trajectories must give the stored keys (a header rewritten to claim another encoder,
    consistently, is refused here). Checksums cannot do this: they are not a MAC, and a learned
    encoder whose weights are not at hand is not checked this way."""
    from .encoders import from_config
    from .keys import normalize
    from .storage import CorruptedFileError

    cfg = mem.encoder_config
    if not isinstance(cfg, dict) or cfg.get("class") not in REBUILDABLE or len(mem) == 0:
        return
    try:
        enc = from_config(cfg)
    except Exception as exc:  # noqa: BLE001 - a header whose encoder cannot be built is damaged
        raise CorruptedFileError(f"{where}: its encoder configuration cannot be rebuilt ({exc})") from None
    if enc.fingerprint != mem.fingerprint:
        raise CorruptedFileError(
            f"{where}: the header's encoder configuration has fingerprint {enc.fingerprint}, but the "
            f"header claims {mem.fingerprint}: the header was altered"
        )
    rows = np.unique(np.linspace(0, len(mem) - 1, min(CLAIM_SAMPLE_ROWS, len(mem))).astype(np.int64))
    keys = normalize(enc.encode(np.asarray(mem.trajectories[rows])), mem.normalization, mem.latent_shape)
    diff = np.abs(keys.astype(np.float64) - np.asarray(mem.keys[rows], np.float64)).max(axis=1)
    if (diff > CLAIM_TOLERANCE).any():
        bad = int(rows[int(np.argmax(diff))])
        raise CorruptedFileError(
            f"{where}: the stored keys were not made by the encoder its header names "
            f"({cfg.get('class')}): re-encoding row {bad} differs by {float(diff.max()):.3g}"
        )


class PersistentMemory:
    """``save``, ``load`` and ``inspect`` of a memory (mixed into ``TrajectoryMemory``)."""

    _origin: Any
    _origins: dict[Any, Any]
    _lock: Any
    _store: Any
    _fingerprint: str
    _latent_shape: tuple[int, int]
    _normalization: str
    _encoder_config: dict[str, Any] | None

    @classmethod
    def _create(cls: type[M], *args: Any, **kwargs: Any) -> M:  # the memory's one constructor
        raise NotImplementedError

    def _record(self) -> MemoryRecord:
        from .storage import MemoryRecord

        s = self._store
        return MemoryRecord(
            keys=s.keys,
            trajectories=s.trajectories,
            ids=s.ids,
            metadata=s.metadata,
            counts=s.counts,
            fingerprint=self._fingerprint,
            latent_shape=self._latent_shape,
            normalization=self._normalization,
            encoder_config=self._encoder_config,
        )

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
        rewriting the existing keys. ``reserve`` (HDF5) is the
        room, in rows, kept for such appends (sparse on disk; default ``n/4 + 1024``).
        A path that holds another memory, or this one changed by another writer since it was
        loaded or saved, raises :class:`~trajmem.errors.ConcurrentWriteError` unless
        ``overwrite=True`` (see :func:`trajmem.storage.save`; saves hold a writer lock).
        ``path`` may also be an fsspec URL of a zarr store (``memory://…/m.zarr``,
        ``s3://bucket/m.zarr``; ``storage_options`` go to fsspec), always written whole.
        """
        from .storage import resolved_path, save

        with self._lock:
            new = save(
                self._record(),
                path,
                origin=self._origins.get(resolved_path(path)),
                reserve=reserve,
                storage_options=storage_options,
                overwrite=overwrite,
            )
            self._origin = new
            if new is not None:
                self._origins[new.path] = new

    @classmethod
    def load(
        cls: type[M],
        path: str | Path,
        *,
        mmap: bool | None = None,
        verify: bool = True,
        storage_options: dict[str, Any] | None = None,
    ) -> M:
        """Load a memory saved by :meth:`save`, checking format, version, shapes and (unless
        ``verify=False``) every block checksum. ``mmap`` (HDF5 only; its default) maps the keys
        instead of reading them into memory. ``path`` may be an fsspec URL of a zarr store."""
        from .storage import CorruptedFileError, load

        record, origin = load(path, mmap=mmap, verify=verify, storage_options=storage_options)
        try:
            mem = cls._create(
                record.keys,
                record.trajectories,
                fingerprint=record.fingerprint,
                latent_shape=record.latent_shape,
                normalization=record.normalization,
                ids=record.ids,
                metadata=record.metadata,
                counts=record.counts,
                encoder_config=record.encoder_config,
                trusted=True,
            )
        except StorageError:
            raise
        except Exception as exc:
            raise CorruptedFileError(f"{str(path)!r}: the arrays are inconsistent ({exc})") from None
        _check_encoder_claim(mem, repr(str(path)))  # the memory layer: storage knows no encoders
        mem._origin = origin
        mem._origins = {} if origin is None else {origin.path: origin}
        return mem

    @staticmethod
    def inspect(path: str | Path, *, storage_options: dict[str, Any] | None = None) -> Info:
        """The header of a saved memory (:class:`trajmem.storage.Info`); no array is read."""
        from .storage import inspect

        return inspect(path, storage_options=storage_options)
