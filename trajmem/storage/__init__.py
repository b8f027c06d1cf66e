"""Persistence: one schema (:mod:`.schema`), two containers (:mod:`.hdf5`, :mod:`.zarr_store`).

``save`` never leaves a half-written memory and appends rows to a memory saved before without
rewriting its keys; ``load`` checks format, version, shapes and (by default) every block
checksum, and can memory-map the keys of an HDF5 file; ``inspect`` reads only the header.
"""

from __future__ import annotations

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
        h = fsspec_store.read_header(path, storage_options)
        nbytes = fsspec_store.size(path, storage_options)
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


def save(
    mem, path: str | Path, *, reserve: int | None = None, storage_options: dict[str, Any] | None = None
) -> Origin | None:
    """Save ``mem`` at ``path`` atomically; append in place when ``path`` holds the memory this
    one was loaded from or last saved to, and only rows were added since.

    ``reserve`` (HDF5): rows of room kept for appends; sparse on disk. Default ``n/4 + 1024``.
    ``path`` may be an fsspec URL of a ``.zarr`` store (:mod:`.fsspec_store`; always written
    whole, returns no origin to append to).
    """
    if fsspec_store.is_url(path):
        container_of(path)
        arrays = memory_arrays(mem)
        fsspec_store.write(path, make_header(mem, arrays), arrays, storage_options)
        return None
    path = Path(path)
    container = container_of(path)
    from . import atomic

    atomic.remove_stale_temps(path)  # siblings left by writers that died
    if container == "zarr" and path.is_dir():
        atomic.remove_stale_temps(path / zarr_store.ROOT_META)
    if container == "hdf5" and path.exists():
        try:
            read_header(path)
        except ForeignFileError:  # never replace a file that is not a memory
            raise ForeignFileError(
                f"{str(path)!r} exists and is not a trajmem memory; refusing to overwrite it"
            ) from None
        except StorageError:
            pass  # a damaged memory may be replaced by a good one
    arrays = memory_arrays(mem)
    origin: Origin | None = getattr(mem, "_origin", None)
    if origin is not None and origin.path == path.resolve() and path.exists() and origin.n <= len(mem):
        try:
            old = read_header(path)
        except StorageError:
            old = None
        if old is not None and old.lineage == origin.lineage and old.seq == origin.seq and old.n == origin.n:
            done = _append(container, path, old, mem, arrays)
            if done is not None:
                return done
    header = make_header(mem, arrays)
    if container == "hdf5":
        if reserve is None:
            reserve = len(mem) // 4 + 1024
        hdf5.write_new(path, header, arrays, int(reserve))
    else:
        zarr_store.write_version(path, header, arrays)
    return Origin(path.resolve(), header.lineage, header.seq, header.n)


def _append(container: str, path: Path, old: Header, mem, arrays) -> Origin | None:
    if set(arrays) != set(old.arrays) or old.fingerprint != mem.fingerprint:
        return None
    if old.n == len(mem):
        return Origin(path.resolve(), old.lineage, old.seq, old.n)  # nothing new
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
    return Origin(path.resolve(), new.lineage, new.seq, new.n)


def load(
    path: str | Path,
    *,
    mmap: bool | None = None,
    verify: bool = True,
    storage_options: dict[str, Any] | None = None,
):
    """Load a memory. ``mmap`` (default: HDF5 yes, zarr no) memory-maps the HDF5 keys;
    ``verify`` checks every block checksum (turn it off only for speed). ``path`` may be an
    fsspec URL of a ``.zarr`` store."""
    from ..memory import TrajectoryMemory

    url = fsspec_store.is_url(path)
    path = path if url else Path(path)
    where = repr(str(path))
    container = container_of(path)
    try:
        if url:
            if mmap:
                raise ConfigError("a memory at a URL cannot be memory-mapped; load it with mmap=False")
            header, arrays = fsspec_store.read_arrays(path, storage_options)
        elif container == "hdf5":
            header, arrays = hdf5.read_arrays(path, mmap=True if mmap is None else mmap)
        else:
            if mmap:
                raise ConfigError("zarr stores cannot be memory-mapped; use an .h5 file for mmap=True")
            header, arrays = zarr_store.read_arrays(path)
    except (StorageError, ConfigError):
        raise
    except Exception as exc:  # anything a damaged file can make a library raise
        raise CorruptedFileError(f"{where}: cannot be read ({exc!r})") from None
    if verify:
        for name, spec in header.arrays.items():
            verify_blocks(arrays[name], spec, name, where)
    metadata = {
        name[5:]: decode_column(arrays[name], header.arrays[name].kind)
        for name in header.arrays
        if name.startswith("meta/")
    }
    try:
        mem = TrajectoryMemory._from_trusted(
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
    except StorageError:
        raise
    except Exception as exc:
        raise CorruptedFileError(f"{where}: the arrays are inconsistent ({exc})") from None
    mem._origin = None if url else Origin(path.resolve(), header.lineage, header.seq, header.n)
    return mem
