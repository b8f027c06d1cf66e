"""Saving and loading a memory: the persistence half of :class:`~trajmem.TrajectoryMemory`.

The memory hands storage a plain :class:`~trajmem.storage.MemoryRecord` and the origin it was
loaded from or last saved to; storage never touches a memory (docs/design/persistence.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from .errors import StorageError

if TYPE_CHECKING:
    from .storage import Info, MemoryRecord

M = TypeVar("M", bound="PersistentMemory")


class PersistentMemory:
    """``save``, ``load`` and ``inspect`` of a memory (mixed into ``TrajectoryMemory``)."""

    _origin: Any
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
                self._record(),
                path,
                origin=self._origin,
                reserve=reserve,
                storage_options=storage_options,
                overwrite=overwrite,
            )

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
        mem._origin = origin
        return mem

    @staticmethod
    def inspect(path: str | Path, *, storage_options: dict[str, Any] | None = None) -> Info:
        """The header of a saved memory (:class:`trajmem.storage.Info`); no array is read."""
        from .storage import inspect

        return inspect(path, storage_options=storage_options)
