"""The zarr v3 container (``.zarr`` directories).

Layout: the root is a zarr group whose attributes name the current version
(``{"trajmem": {"format": ..., "current": "v000002"}}``); each version is a subgroup holding
the arrays (chunked along rows; every chunk ends in a CRC-32C codec) and the header in its
attributes. A save writes a new version beside the old one and then replaces the root's
``zarr.json`` atomically: a crash leaves the old version current or the new one, never
neither. An append hard-links the old version's full chunk files into the new version (no
existing key is rewritten) and writes only the last partial chunk and the new ones. The
version before the current one is kept so that a reader in the middle of a load survives one
replacement; older ones are deleted.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..errors import StorageError
from . import atomic
from .schema import FORMAT_NAME, CorruptedFileError, ForeignFileError, Header, crc32c

ROOT_META = "zarr.json"
WRITING = ".trajmem-first-save"  # written first into a new store, removed once it is complete


def _root_attrs(path: Path) -> dict:
    meta = path / ROOT_META
    if not path.exists():
        raise StorageError(f"memory store {str(path)!r} does not exist")
    if not path.is_dir() or not meta.exists():
        raise ForeignFileError(f"{str(path)!r} is not a zarr v3 store (no {ROOT_META})")
    return parse_pointer(meta.read_bytes(), repr(str(path)))


def parse_pointer(text: bytes | str, where: str) -> dict:
    """The ``trajmem`` attributes of a store's root ``zarr.json``, checked (format, version
    name, pointer checksum)."""
    try:
        doc = json.loads(text)
    except Exception as exc:
        raise CorruptedFileError(f"{where}: {ROOT_META} is unreadable ({exc})") from None
    attrs = doc.get("attributes", {}) if isinstance(doc, dict) else {}
    tm = attrs.get("trajmem") if isinstance(attrs, dict) else None
    if not isinstance(tm, dict) or tm.get("format") != FORMAT_NAME:
        raise ForeignFileError(f"{where} is a zarr store but not a trajmem memory")
    cur = tm.get("current")
    if not isinstance(cur, str) or not cur.startswith("v") or "/" in cur:
        raise CorruptedFileError(f"{where}: invalid current version {cur!r}")
    if tm.get("crc32c") != _pointer_crc(cur, tm.get("lineage"), tm.get("seq")):
        raise CorruptedFileError(f"{where}: the pointer to the current version is corrupted")
    return tm


def _pointer_crc(current: str, lineage: object, seq: object) -> int:
    return crc32c(json.dumps([current, lineage, seq]).encode())


def pointer_doc(current: str, header: Header) -> bytes:
    """The root ``zarr.json`` that makes version ``current`` the store's memory."""
    pointer = {
        "format": FORMAT_NAME,
        "current": current,
        "lineage": header.lineage,
        "seq": header.seq,
        "crc32c": _pointer_crc(current, header.lineage, header.seq),
    }
    return json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {"trajmem": pointer}}).encode()


def _write_root(path: Path, current: str, header: Header) -> None:
    doc = pointer_doc(current, header)
    atomic.write_file(path / ROOT_META, lambda p: p.write_bytes(doc))


def read_header(path: Path) -> tuple[Header, Path]:
    where = repr(str(path))
    root = _root_attrs(path)
    cur = root["current"]
    vdir = path / cur
    meta = vdir / ROOT_META
    if not meta.exists():
        raise CorruptedFileError(f"{where}: the current version {cur!r} is missing")
    return parse_version_header(meta.read_bytes(), root, where), vdir


def parse_version_header(text: bytes | str, root: dict, where: str) -> Header:
    """The header in a version's ``zarr.json``, checked against its checksum and the pointer."""
    cur = root["current"]
    try:
        doc = json.loads(text)
        body = doc["attributes"]["trajmem_header"]
        crc = doc["attributes"]["trajmem_header_crc32c"]
    except Exception as exc:
        raise CorruptedFileError(f"{where}: the header of version {cur!r} is unreadable ({exc!r})") from None
    header = Header.from_json(json.dumps(body), where)
    if crc != crc32c(header.to_json().encode()):
        raise CorruptedFileError(f"{where}: the header of version {cur!r} fails its checksum")
    if (header.lineage, header.seq) != (root.get("lineage"), root.get("seq")):
        raise CorruptedFileError(f"{where}: version {cur!r} is not the one the store points to")
    header.check(where)
    return header


def _chunk_rows(arr: np.ndarray) -> int:
    row = max(int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize, 1)
    return max(1, min(len(arr), (16 << 20) // row))


def _create(group, name: str, arr: np.ndarray, chunk_rows: int):
    from zarr.codecs import Crc32cCodec

    return group.create_array(
        name,
        shape=arr.shape,
        dtype=arr.dtype,
        chunks=(chunk_rows, *arr.shape[1:]),
        compressors=[Crc32cCodec()],
        filters=[],
        fill_value=0,
        overwrite=True,
        config={"write_empty_chunks": True},  # every chunk on disk: a missing one is an error
    )


def header_attrs(header: Header) -> dict:
    """The attributes of a version group: the header and its checksum."""
    return {
        "trajmem_header": json.loads(header.to_json()),
        "trajmem_header_crc32c": crc32c(header.to_json().encode()),
    }


def write_rows(z, arr: np.ndarray, start: int, chunk: int) -> None:
    """Write rows ``start:`` of ``arr`` into the zarr array ``z`` in slabs of about 64 MB."""
    step = max(chunk, (64 << 20) // max(arr[:1].nbytes, 1) // chunk * chunk)
    for s in range(start, len(arr), step):
        z[s : s + step] = np.ascontiguousarray(arr[s : s + step])


def version_number(name: str) -> int | None:
    """The number of a version directory ``vNNNNNN`` or ``vNNNNNN_<tag>``, else None."""
    head = name[1:].split("_", 1)[0]
    return int(head) if name[:1] == "v" and head.isdigit() else None


def next_version(names, *, tagged: bool = False) -> str:
    """The name after the highest version among ``names``; ``tagged`` adds a random tag
    (``vNNNNNN_<tag>``) for stores without a writer lock, so two writers that never saw each
    other's versions cannot pick the same directory."""
    nums = [v for v in (version_number(n) for n in names) if v is not None]
    name = f"v{max(nums, default=0) + 1:06d}"
    return f"{name}_{uuid.uuid4().hex[:8]}" if tagged else name


def _next_version(path: Path) -> str:
    return next_version([p.name for p in path.iterdir() if p.is_dir()] if path.exists() else [])


def _open_group(vdir: Path, mode: Literal["r", "r+", "a", "w", "w-"]) -> Any:
    import zarr
    from zarr.storage import LocalStore

    return zarr.open_group(store=LocalStore(str(vdir)), mode=mode)


def _gc(path: Path, keep: set[str]) -> None:
    for p in path.iterdir():
        if p.is_dir() and version_number(p.name) is not None and p.name not in keep:
            shutil.rmtree(p, ignore_errors=True)


def write_version(
    path: Path,
    header: Header,
    arrays: dict[str, tuple[np.ndarray, str]],
    *,
    base: tuple[Path, Header] | None = None,
    fresh: bool = False,
) -> None:
    """Write ``arrays`` as a new version and make it current. With ``base`` (the current
    version's directory and header), full chunks of rows ``< base.n`` are hard-linked.

    ``fresh``: ``path`` holds no memory (absent, empty, or a store whose first save was
    interrupted, which is cleared): the marker :data:`WRITING` goes in first and comes out
    after the pointer, so a crash leaves a store the next save recognises as its own."""
    if fresh:
        if path.exists():
            for p in path.iterdir():  # what an interrupted first save left (the caller checked)
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        path.mkdir(exist_ok=True)
        (path / WRITING).write_bytes(b"")
        atomic.fsync_path(path / WRITING)
        atomic.fsync_dir(path)
        prev = None
    else:
        prev = _root_attrs(path)["current"]
    version = _next_version(path)
    vdir = path / version
    try:
        group = _open_group(vdir, "w")
        group.attrs.update(header_attrs(header))
        for name, (arr, _) in arrays.items():
            if base is not None:
                chunk = _linked_chunk_rows(base[0], name)
            else:
                chunk = _chunk_rows(arr)
            z = _create(group, name, arr, chunk)
            start = 0
            if base is not None and chunk:
                start = _link_full_chunks(base[0] / name, vdir / name, base[1].n // chunk)
                start *= chunk
            write_rows(z, arr, start, chunk)
        atomic.fsync_tree(vdir)
    except BaseException:
        shutil.rmtree(vdir, ignore_errors=True)
        raise
    _write_root(path, version, header)
    if fresh:
        (path / WRITING).unlink()
        atomic.fsync_dir(path)
    _gc(path, {version} | ({prev} if prev else set()))


def _linked_chunk_rows(old_vdir: Path, name: str) -> int:
    meta = json.loads((old_vdir / name / ROOT_META).read_text())
    return int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])


def _link_full_chunks(old: Path, new: Path, full: int) -> int:
    """Hard-link chunk files ``c/<i>/...`` with ``i < full`` from ``old`` into ``new``."""
    croot = old / "c"
    if not croot.exists():
        return 0
    for dirpath, _, files in os.walk(croot):
        rel = Path(dirpath).relative_to(old)
        parts = rel.parts
        for fname in files:
            idx = (parts[1:] + (fname,))[0]
            if not idx.isdigit() or int(idx) >= full:
                continue
            dst = new / rel / fname
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(Path(dirpath) / fname, dst)
            except OSError:  # file systems without hard links: copy
                shutil.copy2(Path(dirpath) / fname, dst)
    return full


#: keys above this many bytes are spilled to disk on a default load (``mmap=None``)
SPILL_BYTES = 1 << 28


def spills_by_default(key_bytes: int) -> bool:
    """Whether a default load (``mmap=None``) of a local zarr memory with ``key_bytes`` of keys
    streams them into a spill file (and maps it) instead of reading them into memory."""
    return key_bytes > SPILL_BYTES


def read_arrays(path: Path, *, spill: bool | None = None) -> tuple[Header, dict[str, np.ndarray]]:
    """Header and arrays of the current version. A writer may replace the version (and delete
    the one before the previous) while this reads: then the read starts over on the new one.

    ``spill``: the keys are streamed, chunk by chunk, into an unlinked file of the spill
    directory (``$TRAJMEM_SPILL``, else ``<cache directory>/spill``: a disk, not a RAM-backed
    ``/tmp``; the file is unlinked before the first byte is written, so nothing is left behind,
    even after a kill -9) and returned memory-mapped, so a memory larger than RAM
    loads with one chunk in memory at a time (zarr chunks carry a checksum codec: they cannot
    be mapped in place). ``None``: spill keys above :data:`SPILL_BYTES`."""
    for _ in range(5):
        before = _root_attrs(path)["current"]
        try:
            return _read_version(path, spill)
        except StorageError:
            if _root_attrs(path)["current"] == before:
                raise
    raise StorageError(f"{str(path)!r} kept being replaced while it was read; try again")


def _read_version(path: Path, spill: bool | None) -> tuple[Header, dict[str, np.ndarray]]:
    where = repr(str(path))
    header, vdir = read_header(path)
    try:
        group = _open_group(vdir, "r")
    except Exception as exc:
        raise CorruptedFileError(f"{where}: cannot open version {vdir.name!r} ({exc!r})") from None
    spec = header.arrays.get("keys")
    if spill is None and spec is not None:
        row_bytes = np.dtype(spec.dtype).itemsize * int(np.prod(spec.row_shape))
        spill = spills_by_default(header.n * row_bytes)
    missing = lambda name, z: _missing_chunks(vdir / name, z)  # noqa: E731
    return header, read_group(group, header, where, missing, spill=("keys",) if spill else ())


def _spilled(z, where: str, name: str) -> np.ndarray:
    """``z`` copied chunk by chunk into a spill file (:mod:`trajmem.storage.spill`), returned as
    a read-only memory map."""
    from .spill import spill_array

    out = spill_array(tuple(z.shape), z.dtype, f"{where}: array {name!r}")
    rows = z.chunks[0]
    try:
        for s in range(0, z.shape[0], rows):
            out[s : s + rows] = z[s : s + rows]
        out.flush()
    except OSError as exc:  # the disk filled while spilling
        raise StorageError(f"{where}: spilling array {name!r} failed ({exc.strerror or exc})") from None
    out.setflags(write=False)
    return out


def read_group(
    group, header: Header, where: str, missing_chunks, *, spill: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    """Every array the header names, read from ``group`` after checking dtype, shape and that
    no chunk is missing (``missing_chunks(name, z)`` lists the absent chunk numbers); the arrays
    named in ``spill`` stream into a memory-mapped spill file instead of RAM."""
    arrays = {}
    for name, spec in header.arrays.items():
        try:
            z = group[name]
        except Exception:
            raise CorruptedFileError(f"{where}: array {name!r} is missing") from None
        if z.dtype != np.dtype(spec.dtype) or tuple(z.shape) != (header.n, *spec.row_shape):
            raise CorruptedFileError(
                f"{where}: array {name!r} is {z.dtype}{z.shape}, the header says "
                f"{spec.dtype} {(header.n, *spec.row_shape)}"
            )
        missing = missing_chunks(name, z)
        if missing:
            raise CorruptedFileError(
                f"{where}: array {name!r} is missing chunk(s) {missing[:5]} "
                f"(rows {missing[0] * z.chunks[0]}..)"
            )
        try:
            arrays[name] = _spilled(z, where, name) if name in spill else z[:]
        except StorageError:
            raise
        except Exception as exc:
            raise CorruptedFileError(f"{where}: array {name!r} cannot be read ({exc!r})") from None
        # zarr reads a chunk that vanished mid-read (a writer's clean-up of an old version) as
        # fill values: the files are never rewritten in place, so all present after means all read
        gone = missing_chunks(name, z)
        if gone:
            raise CorruptedFileError(
                f"{where}: array {name!r} lost chunk(s) {gone[:5]} while it was read "
                "(the version was removed under the reader)"
            )
    return arrays


def chunk_keys(z) -> list[tuple[str, ...]]:
    """The chunk keys (``c/<i>/0…``) a complete array of rows ``z.shape[0]`` must have."""
    want = -(-z.shape[0] // z.chunks[0])
    tail = ("0",) * (len(z.shape) - 1)  # one chunk across the other dimensions
    return [("c", str(i), *tail) for i in range(want)]


def _missing_chunks(adir: Path, z) -> list[int]:
    """A missing chunk would read as fill values: list them, to make that an error instead."""
    return [i for i, key in enumerate(chunk_keys(z)) if not adir.joinpath(*key).is_file()]
