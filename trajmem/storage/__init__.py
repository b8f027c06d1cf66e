"""Persistence: one schema (:mod:`.schema`), two containers (:mod:`.hdf5`, :mod:`.zarr_store`).

``save`` never leaves a half-written memory and appends rows to a memory saved before without
rewriting its keys; ``load`` checks format, version, shapes and (by default) every block
checksum, and can memory-map the keys of an HDF5 file; ``inspect`` reads only the header.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..errors import ConfigError, StorageError
from . import fsspec_store, hdf5, zarr_store
from .schema import (
    CorruptedFileError,
    ForeignFileError,
    Header,
    MemoryRecord,
    TruncatedFileError,
    UnsupportedVersionError,
    checksums_for_append,
    decode_column,
    make_header,
    memory_arrays,
    verify_blocks,
)

Container = Literal["hdf5", "zarr"]

__all__ = [
    "save",
    "load",
    "inspect",
    "Info",
    "MemoryRecord",
    "Origin",
    "container_of",
    "CorruptedFileError",
    "ForeignFileError",
    "TruncatedFileError",
    "UnsupportedVersionError",
]


def container_of(path: str | Path) -> Container:
    suffix = Path(str(path).rstrip("/")).suffix.lower()
    if fsspec_store.is_url(path):
        if suffix != ".zarr":
            raise ConfigError(f"a memory at a URL is a zarr store: name it <name>.zarr, not {str(path)!r}")
        return "zarr"
    if suffix in (".h5", ".hdf5"):
        return "hdf5"
    if suffix == ".zarr":
        return "zarr"
    raise ConfigError(f"cannot tell the container of {str(path)!r}: use .h5/.hdf5 (HDF5) or .zarr (zarr v3)")


@dataclass(frozen=True)
class Origin:
    """Where a memory object was last saved or loaded, to append to it later."""

    path: Path
    lineage: str
    seq: int
    n: int


@dataclass(frozen=True)
class Info:
    """The header of a memory file, read without touching its arrays."""

    path: str
    container: str
    n: int
    latent_shape: tuple[int, int]
    dim: int
    horizon: int
    normalization: str
    fingerprint: str
    encoder: dict[str, Any] | None
    encoder_checkpoint: str | None
    key_dtype: str
    metadata_columns: list[str]
    has_counts: bool
    format_version: int
    trajmem_version: str
    bytes_on_disk: int
    key_bytes: int

    def as_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    seen, total = set(), 0
    for p in path.rglob("*"):
        if p.is_file():
            st = p.stat()
            if (st.st_dev, st.st_ino) not in seen:
                seen.add((st.st_dev, st.st_ino))
                total += st.st_size
    return total


def read_header(path: Path) -> Header:
    if container_of(path) == "hdf5":
        header, f = hdf5.read_header(path)
        f.close()
        return header
    return zarr_store.read_header(path)[0]


def inspect(path: str | Path, *, storage_options: dict[str, Any] | None = None) -> Info:
    """Header facts of a saved memory (count, dims, encoder, normalisation, sizes, version).
    ``path`` may be an fsspec URL (``storage_options`` go to fsspec)."""
    if fsspec_store.is_url(path):
        container_of(path)
        h = fsspec_store.read_header(str(path), storage_options)
        nbytes = fsspec_store.size(str(path), storage_options)
    else:
        path = Path(path)
        h = read_header(path)
        nbytes = _size(path)
    return Info(
        path=str(path),
        container=container_of(path),
        n=h.n,
        latent_shape=h.latent_shape,
        dim=h.dim,
        horizon=h.horizon,
        normalization=h.normalization,
        fingerprint=h.fingerprint,
        encoder=h.encoder_config,
        encoder_checkpoint=h.encoder_checkpoint,
        key_dtype=h.key_dtype,
        metadata_columns=h.metadata_columns,
        has_counts=h.has_counts,
        format_version=h.version,
        trajmem_version=h.trajmem_version,
        bytes_on_disk=nbytes,
        key_bytes=h.n * h.dim * 4,
    )


def resolved_path(path: str | Path) -> Path | str:
    """The key a local save is remembered under (absolute, through symbolic links, as
    :func:`save` writes it); a URL as it is."""
    if fsspec_store.is_url(path):
        return str(path)
    return Path(os.path.realpath(os.path.abspath(path)))


def save(
    mem: MemoryRecord,
    path: str | Path,
    *,
    origin: Origin | None = None,
    reserve: int | None = None,
    storage_options: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Origin | None:
    """Save ``mem`` at ``path`` atomically; append in place when ``path`` holds the memory this
    one was loaded from or last saved to (``origin``, as :func:`load` and the previous save
    returned it), unchanged since, and only rows were added. Returns the new origin (``None``
    for a URL).

    Every save and append to a local path holds the path's writer lock (:mod:`.lock`) from
    before the first byte to the commit, and checks at commit what the path holds: a memory this
    one does not descend from, or one that moved on since this memory was loaded or saved
    (another writer appended or saved), raises :class:`~trajmem.errors.ConcurrentWriteError`
    instead of being overwritten, unless ``overwrite=True``. A damaged memory is not replaced
    without ``overwrite=True`` either; a file or store that is not a trajmem memory never is. A
    zarr store whose first save was interrupted (trajmem's marker inside) is replaced. A path
    that is a symbolic link is written through: the link stays, its target gets the memory.

    ``reserve`` (HDF5): rows of room kept for appends; sparse on disk. Default ``n/4 + 1024``.
    ``path`` may be an fsspec URL of a ``.zarr`` store (:mod:`.fsspec_store`; always written
    whole, and refused when the store's pointer changed while the save was writing).
    """
    bad_reserve = isinstance(reserve, bool) or not isinstance(reserve, (int, np.integer)) or reserve < 0
    if reserve is not None and bad_reserve:
        raise ConfigError(f"reserve must be a non-negative number of rows, got {reserve!r}")
    if not isinstance(overwrite, bool):
        raise ConfigError(f"overwrite must be True or False, got {overwrite!r}")
    if fsspec_store.is_url(path):
        container_of(path)
        arrays = memory_arrays(mem)
        fsspec_store.write(str(path), make_header(mem, arrays), arrays, storage_options)
        return None
    container = container_of(path)
    path = Path(resolved_path(path))  # through a symbolic link, to its target
    from ..errors import TrajmemError
    from .lock import writer_lock

    with writer_lock(path):
        try:
            return _save_locked(mem, origin, path, container, reserve, overwrite)
        except TrajmemError:
            raise
        except Exception as exc:  # a full disk, a quota, an I/O error, a read-only file system
            cause = f"{type(exc).__name__}: {exc}"
            errno = getattr(exc, "errno", None)
            if errno is not None:
                cause = f"{os.strerror(errno)} ({cause})"
            raise StorageError(
                f"saving to {str(path)!r} failed while writing ({cause}); what was saved there before "
                "is unchanged"
            ) from exc


def _state(path: Path, container: str) -> tuple[str, Header | None, str]:
    """What ``path`` holds: ``("absent" | "memory" | "partial" | "damaged", header, why)``;
    raises :class:`ForeignFileError` for anything that is not a trajmem memory."""
    refuse = f"{str(path)!r} exists and is not a trajmem memory; refusing to overwrite it"
    if not path.exists():
        return "absent", None, ""
    if container == "hdf5":
        if path.is_dir():
            raise ForeignFileError(f"{refuse} (it is a directory)")
        try:
            return "memory", read_header(path), ""
        except ForeignFileError as exc:
            if hdf5.looks_like_ours(path):  # HDF5 cannot open it, but it is a damaged memory
                return "damaged", None, str(exc)
            raise ForeignFileError(refuse) from None
        except StorageError as exc:
            return "damaged", None, str(exc)
    if not path.is_dir():
        raise ForeignFileError(f"{refuse} (it is a file, a zarr store is a directory)")
    marker = (path / zarr_store.WRITING).exists()
    if not (path / zarr_store.ROOT_META).exists():
        if marker:
            return "partial", None, ""
        if any(path.iterdir()):
            raise ForeignFileError(refuse)
        return "absent", None, ""
    try:
        return "memory", read_header(path), ""
    except ForeignFileError:
        raise ForeignFileError(refuse) from None
    except StorageError as exc:
        return ("partial" if marker else "damaged"), None, str(exc)


def _save_locked(
    mem: MemoryRecord, origin: Origin | None, path: Path, container: str, reserve, overwrite: bool
) -> Origin:
    from ..errors import ConcurrentWriteError
    from . import atomic

    atomic.remove_stale_temps(path)  # siblings left by writers that died
    if container == "zarr" and path.is_dir():
        atomic.remove_stale_temps(path / zarr_store.ROOT_META)
    state, current, why = _state(path, container)
    if state == "memory" and container == "zarr" and (path / zarr_store.WRITING).exists():
        # a first save killed after its pointer, before removing its marker: the store is
        # complete, so the marker goes (a marker may only ever mean "never completed")
        (path / zarr_store.WRITING).unlink()
    where = repr(str(path))
    ours = False
    if state == "memory":
        assert current is not None  # _state gives the header of every "memory"
        here = origin is not None and origin.path == path
        ours = origin is not None and here and (current.lineage, current.seq) == (origin.lineage, origin.seq)
        if not ours and not overwrite:
            if origin is not None and here and current.lineage == origin.lineage:
                raise ConcurrentWriteError(
                    f"{where} changed since this memory was loaded or saved (version {origin.seq} with "
                    f"{origin.n} rows then, version {current.seq} with {current.n} rows now: another writer "
                    "saved or appended); saving would erase that. Load it again and redo the change, or "
                    "pass overwrite=True to replace it"
                )
            raise ConcurrentWriteError(
                f"{where} holds another memory ({current.n} rows, lineage {current.lineage}) that this one "
                "was not loaded from; pass overwrite=True to replace it"
            )
    elif state == "damaged" and not overwrite:
        raise CorruptedFileError(
            f"{where} holds a damaged memory ({why}); saving over it would lose what is left of it: "
            "pass overwrite=True to replace it"
        )
    arrays = memory_arrays(mem, "utf8" if container == "hdf5" else "codepoints")
    if ours and origin is not None and current is not None and origin.n <= len(mem):
        done = _append(container, path, current, mem, arrays)
        if done is not None:
            return done
    header = make_header(mem, arrays)
    if container == "hdf5":
        if reserve is None:
            reserve = len(mem) // 4 + 1024
        hdf5.write_new(path, header, arrays, int(reserve))
    else:
        zarr_store.write_version(path, header, arrays, fresh=state != "memory")
    return Origin(path, header.lineage, header.seq, header.n)


def _append(container: str, path: Path, old: Header, mem, arrays) -> Origin | None:
    if set(arrays) != set(old.arrays) or old.fingerprint != mem.fingerprint:
        return None
    if old.n == len(mem):
        if container == "hdf5" and not hdf5.repair_n_rows(path, old.n):
            return None  # a stale n_rows that cannot be set in place: the file is rewritten
        return Origin(path, old.lineage, old.seq, old.n)  # nothing new
    specs = {}
    for name, (arr, kind) in arrays.items():
        spec = old.arrays[name]
        if spec.dtype != arr.dtype.str or spec.row_shape != tuple(arr.shape[1:]) or spec.kind != kind:
            return None
        specs[name] = type(spec)(
            dtype=spec.dtype,
            row_shape=spec.row_shape,
            block_rows=spec.block_rows,
            kind=kind,
            checksums=tuple(checksums_for_append(arr, spec, old.n)),
        )
    from dataclasses import replace

    new = replace(old, n=len(mem), arrays=specs, seq=old.seq + 1)
    if container == "hdf5":
        if not hdf5.append(path, old, new, arrays):
            return None
    else:
        _, vdir = zarr_store.read_header(path)
        zarr_store.write_version(path, new, arrays, base=(vdir, old))
    return Origin(path, new.lineage, new.seq, new.n)


SAMPLE_ROWS = 1024


def _check_claims(header: Header, keys: np.ndarray, where: str, *, full: bool) -> None:
    """What the header claims, checked against the data where that is cheap: keys finite and
    of unit norm under the declared normalisation (every row with ``full``, else an evenly
    spread sample), and the fingerprint recomputed from the stored encoder configuration where
    the encoder is rebuilt without weights. A header edited consistently (checksums
    recomputed) to claim another normalisation or encoder is refused here."""
    from ..keys import check_unit_keys

    rows = (
        None if full or len(keys) <= SAMPLE_ROWS else np.linspace(0, len(keys) - 1, SAMPLE_ROWS).astype(int)
    )
    if rows is not None:  # a sample: gathered without the kernel's read-ahead of each row
        from .random_access import random_access

        keys = random_access(keys)
    why = check_unit_keys(keys, header.normalization, header.latent_shape, rows=rows)
    if why is not None:
        raise CorruptedFileError(f"{where}: {why}; the file does not hold what its header says")


def load(
    path: str | Path,
    *,
    mmap: bool | None = None,
    verify: bool = True,
    storage_options: dict[str, Any] | None = None,
) -> tuple[MemoryRecord, Origin | None]:
    """Read a memory: its :class:`MemoryRecord` and where it came from (``None`` for a URL,
    which is always saved whole). ``mmap`` memory-maps the keys: HDF5 maps them in place (the
    default); zarr, whose chunks carry a checksum codec, streams them chunk by chunk into an
    unlinked spill file and maps that (the default above 256 MB of keys;
    ``$TRAJMEM_SPILL``, else ``<cache directory>/spill``); ``False`` reads them into RAM.
    ``verify`` checks every block checksum (turn it off only for speed). ``path`` may be an
    fsspec URL of a ``.zarr`` store."""
    url = fsspec_store.is_url(path)
    where = repr(str(path))
    container = container_of(path)
    try:
        if url:
            if mmap:
                raise ConfigError("a memory at a URL cannot be memory-mapped; load it with mmap=False")
            header, arrays = fsspec_store.read_arrays(str(path), storage_options)
        elif container == "hdf5":
            header, arrays = hdf5.read_arrays(Path(path), mmap=True if mmap is None else mmap)
        else:
            header, arrays = zarr_store.read_arrays(Path(path), spill=mmap)
    except (StorageError, ConfigError):
        raise
    except Exception as exc:  # anything a damaged file can make a library raise
        raise CorruptedFileError(f"{where}: cannot be read ({exc!r})") from None
    if verify:
        for name, spec in header.arrays.items():
            verify_blocks(arrays[name], spec, name, where)
    _check_claims(header, arrays["keys"], where, full=verify)
    metadata = {
        name[5:]: decode_column(arrays[name], header.arrays[name].kind)
        for name in header.arrays
        if name.startswith("meta/")
    }
    record = MemoryRecord(
        keys=arrays["keys"],
        trajectories=np.asarray(arrays["trajectories"]),
        ids=np.asarray(arrays["ids"]),
        metadata=metadata,
        counts=None if "counts" not in arrays else np.asarray(arrays["counts"]),
        fingerprint=header.fingerprint,
        latent_shape=header.latent_shape,
        normalization=header.normalization,
        encoder_config=header.encoder_config,
    )
    origin = None if url else Origin(Path(os.path.realpath(path)), header.lineage, header.seq, header.n)
    return record, origin
