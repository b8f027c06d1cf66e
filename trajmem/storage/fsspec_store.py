"""The zarr container on any fsspec file system: ``memory://``, ``file://``, ``s3://``, ``gs://`` …

The layout and every check are those of :mod:`.zarr_store` (a root ``zarr.json`` pointing at
the current version ``vNNNNNN/``, CRC-32C on every chunk, a missing chunk is an error), so a
store copied between a local disk and an object store stays loadable. What an object store
lacks is renaming directories and hard links, so the save differs:

- a version is written completely under a fresh prefix, then the pointer: written under a
  temporary key and moved onto ``zarr.json`` (``fs.mv``: a rename on disks, one single-object
  copy on object stores); a reader sees the old pointer or the new one, never a half-written
  one, and the version it names is always complete;
- versions are write-once: saving to a URL writes the whole memory (appends that keep the old
  chunks need hard links; use a local path for those);
- the version before the current one is kept for readers in the middle of a load, older ones
  are deleted.

``storage_options`` go to fsspec unchanged (credentials, endpoints).
"""

from __future__ import annotations

import uuid
from typing import Any

import numpy as np

from ..errors import ConcurrentWriteError, ConfigError, StorageError
from . import zarr_store
from .schema import CorruptedFileError, ForeignFileError, Header

ROOT_META = zarr_store.ROOT_META


def is_url(path: object) -> bool:
    """Whether ``path`` names a location through fsspec (``protocol://…``)."""
    return isinstance(path, str) and "://" in path


def options(url: str, storage_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """The fsspec options trajmem opens ``url`` with: the caller's, plus ``auto_mkdir`` on
    local disks (zarr writes chunks under directories that do not exist yet)."""
    opts = dict(storage_options or {})
    if url.split("://", 1)[0] in ("file", "local"):
        opts.setdefault("auto_mkdir", True)  # object stores have no directories to make
    return opts


def filesystem(url: str, storage_options: dict[str, Any] | None = None) -> tuple[Any, str]:
    """``(fs, path)``: the fsspec file system of ``url`` and the path inside it."""
    try:
        import fsspec
    except ImportError:
        raise ConfigError(f"{url!r} needs fsspec: pip install trajmem[dask] (or fsspec)") from None
    try:
        fs, root = fsspec.core.url_to_fs(url, **options(url, storage_options))
    except (ValueError, ImportError) as exc:
        raise ConfigError(f"fsspec cannot open {url!r}: {exc}") from None
    return fs, root.rstrip("/")


def _store(url: str, storage_options: dict[str, Any] | None, read_only: bool):
    import warnings

    from zarr.storage import FsspecStore

    with warnings.catch_warnings():  # zarr warns about synchronous file systems it wraps itself
        warnings.simplefilter("ignore")
        return FsspecStore.from_url(url, storage_options=options(url, storage_options), read_only=read_only)


def _pointer(fs, root: str, where: str) -> dict:
    meta = f"{root}/{ROOT_META}"
    try:
        text = fs.cat_file(meta)
    except FileNotFoundError:
        if fs.exists(root) and fs.ls(root, detail=False):
            raise ForeignFileError(f"{where} is not a zarr v3 store (no {ROOT_META})") from None
        raise StorageError(f"memory store {where} does not exist") from None
    return zarr_store.parse_pointer(text, where)


def read_header(url: str, storage_options: dict[str, Any] | None = None) -> Header:
    """The header of the current version of the store at ``url``."""
    fs, root = filesystem(url, storage_options)
    where = repr(url)
    return _header_at(fs, root, _pointer(fs, root, where), where)


def _header_at(fs, root: str, ptr: dict, where: str) -> Header:
    try:
        text = fs.cat_file(f"{root}/{ptr['current']}/{ROOT_META}")
    except FileNotFoundError:
        raise CorruptedFileError(f"{where}: the current version {ptr['current']!r} is missing") from None
    return zarr_store.parse_version_header(text, ptr, where)


def size(url: str, storage_options: dict[str, Any] | None = None) -> int:
    """Bytes stored under ``url`` (every version)."""
    fs, root = filesystem(url, storage_options)
    return int(fs.du(root))


def write(
    url: str,
    header: Header,
    arrays: dict[str, tuple[np.ndarray, str]],
    storage_options: dict[str, Any] | None = None,
) -> None:
    """Write ``arrays`` as a new version of the store at ``url`` and make it current."""
    import zarr

    fs, root = filesystem(url, storage_options)
    where = repr(url)
    prev = None
    pointer_before = _read_pointer(fs, root)
    if pointer_before is not None:
        try:
            prev = _pointer(fs, root, where)["current"]
        except ForeignFileError:
            raise ForeignFileError(
                f"{where} exists and is not a trajmem memory; refusing to overwrite it"
            ) from None
        except StorageError:
            prev = None  # a damaged memory may be replaced by a good one
    elif fs.exists(root) and fs.ls(root, detail=False):
        raise ForeignFileError(f"{where} exists and is not a trajmem memory; refusing to overwrite it")
    names = [p.rstrip("/").rsplit("/", 1)[-1] for p in fs.ls(root, detail=False)] if fs.exists(root) else []
    version = zarr_store.next_version(names, tagged=True)
    vurl = f"{url.rstrip('/')}/{version}"
    try:
        group = zarr.open_group(store=_store(vurl, storage_options, read_only=False), mode="w")
        group.attrs.update(zarr_store.header_attrs(header))
        for name, (arr, _) in arrays.items():
            chunk = zarr_store._chunk_rows(arr)
            z = zarr_store._create(group, name, arr, chunk)
            zarr_store.write_rows(z, arr, 0, chunk)
    except BaseException:
        _remove(fs, f"{root}/{version}")
        raise
    # no lock exists on an object store: refuse if another writer moved the pointer meanwhile
    # (compare-before-move; two writers racing inside this window remain possible on stores
    # without conditional writes)
    if _read_pointer(fs, root) != pointer_before:
        _remove(fs, f"{root}/{version}")
        raise ConcurrentWriteError(
            f"{where} was saved by another writer while this save was writing; nothing of this save "
            "was kept: load the store again and redo the change"
        )
    _put(fs, f"{root}/{ROOT_META}", zarr_store.pointer_doc(version, header))  # current from here
    keep = {version} | ({prev} if prev else set())
    for name in names:
        if zarr_store.version_number(name) is not None and name not in keep:
            _remove(fs, f"{root}/{name}")


def put(url: str, data: bytes, storage_options: dict[str, Any] | None = None) -> None:
    """Put ``data`` at ``url`` so that a reader sees the old object or the new, never a part:
    written under a temporary key beside it, then moved onto it."""
    fs, path = filesystem(url, storage_options)
    _put(fs, path, data)


def _read_pointer(fs, root: str) -> bytes | None:
    try:
        return fs.cat_file(f"{root}/{ROOT_META}")
    except (FileNotFoundError, OSError):
        return None


def _put(fs, path: str, data: bytes) -> None:
    parent, name = path.rstrip("/").rsplit("/", 1)
    fs.makedirs(parent, exist_ok=True)
    tmp = f"{parent}/.{name}.tmp-{uuid.uuid4().hex}"
    fs.pipe_file(tmp, data)
    fs.mv(tmp, path)


def _remove(fs, path: str) -> None:
    try:
        fs.rm(path, recursive=True)
    except (FileNotFoundError, OSError):
        pass


def read_arrays(
    url: str, storage_options: dict[str, Any] | None = None
) -> tuple[Header, dict[str, np.ndarray]]:
    """Header and arrays of the current version, after the checks of :mod:`.zarr_store`."""
    import zarr

    fs, root = filesystem(url, storage_options)
    where = repr(url)
    for _ in range(5):  # a writer may replace the version while this reads: start over
        ptr = _pointer(fs, root, where)
        before = ptr["current"]
        try:
            header = _header_at(fs, root, ptr, where)
            vurl = f"{url.rstrip('/')}/{before}"
            try:
                group = zarr.open_group(store=_store(vurl, storage_options, read_only=True), mode="r")
            except Exception as exc:
                raise CorruptedFileError(f"{where}: cannot open version {before!r} ({exc!r})") from None

            def missing(name: str, z, vroot: str = f"{root}/{before}") -> list[int]:
                prefix = fs._strip_protocol(f"{vroot}/{name}/c").rstrip("/") + "/"
                fs.invalidate_cache(prefix)  # a cached listing would hide a chunk removed since
                try:
                    found = {p[len(prefix) :] for p in fs.find(prefix) if p.startswith(prefix)}
                except FileNotFoundError:
                    found = set()
                return [i for i, key in enumerate(zarr_store.chunk_keys(z)) if "/".join(key[1:]) not in found]

            return header, zarr_store.read_group(group, header, where, missing)
        except StorageError:
            if _pointer(fs, root, where)["current"] == before:
                raise
    raise StorageError(f"{where} kept being replaced while it was read; try again")
