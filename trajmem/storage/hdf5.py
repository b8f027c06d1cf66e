"""The HDF5 container (``.h5``, ``.hdf5``).

Layout: root attributes ``trajmem_format`` / ``trajmem_format_version`` (for people browsing
the file); dataset ``header`` (2, S) uint8 holding two copies of the JSON header, each behind a
magic, a sequence number, a length and a CRC-32C; one contiguous, unfiltered dataset per array
(``keys``, ``trajectories``, ``ids``, ``counts``, ``meta/<name>``) with room for more rows than
the header's ``n``, so that keys can be memory-mapped and rows appended in place. Strings are
HDF5 fixed-width UTF-8 strings. For an h5py user, every dataset and the root carry an
attribute ``n_rows``: the rows in use (the rest of a dataset is room reserved for appends).

A full save writes a temporary sibling and renames it into place. An append writes the new
rows into the reserved room with plain ``pwrite`` (HDF5's own metadata is never touched after
the file is first closed, so the file stays valid HDF5 at every instant), then the header into
the slot not in use, fsyncs, and then into the other slot: a crash leaves either the old
header (old memory) or the new one (new memory) valid. The ``n_rows`` attributes follow last,
written in place at the byte offsets of their values (found once, when the file is made, from a
random sentinel, and recorded in the root attribute ``trajmem_n_rows_at``); they are advisory —
the header is what trajmem reads — and after a crash between the two they still describe a
consistent, older set of rows.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import StorageError
from . import atomic
from .random_access import attach_twin
from .schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    CorruptedFileError,
    ForeignFileError,
    Header,
    TruncatedFileError,
    crc32c,
)

_MAGIC = b"TRJMHDR1"
_SLOT_HEAD = struct.Struct("<8sQQI")  # magic, seq, length, crc32c of the JSON


def _pack(header: Header, slot_bytes: int) -> np.ndarray:
    body = header.to_json().encode()
    raw = _SLOT_HEAD.pack(_MAGIC, header.seq, len(body), crc32c(body)) + body
    if len(raw) > slot_bytes:
        raise ValueError("header outgrew its slot")
    out = np.zeros(slot_bytes, np.uint8)
    out[: len(raw)] = np.frombuffer(raw, np.uint8)
    return out


def _unpack(slot: np.ndarray) -> tuple[int, bytes] | None:
    raw = slot.tobytes()
    if len(raw) < _SLOT_HEAD.size:
        return None
    magic, seq, length, crc = _SLOT_HEAD.unpack_from(raw)
    body = raw[_SLOT_HEAD.size : _SLOT_HEAD.size + length]
    if magic != _MAGIC or len(body) != length or crc32c(body) != crc:
        return None
    return seq, body


def h5file(path: Path, mode: str = "r"):
    """``h5py.File(path, mode)`` without HDF5's file locks (trajmem's writer lock guards
    writers; readers never block one). Where the file is already open in this process through
    h5py with its default locking, HDF5 refuses other locking flags: a read then opens it as
    that handle did, and a write says which handle to close."""
    import h5py

    try:
        return h5py.File(path, mode, locking=False)
    except OSError as exc:
        if "locking flag" not in str(exc) and "already open" not in str(exc):
            raise
        if mode == "r":
            return h5py.File(path, "r")
        raise StorageError(
            f"{str(path)!r} is open in this process through another h5py handle ({exc}): close it "
            "(f.close()) before saving or appending to this memory"
        ) from None


def _open(path: Path):
    if not path.exists():
        raise StorageError(f"memory file {str(path)!r} does not exist")
    try:
        return h5file(path, "r")
    except StorageError:
        raise
    except Exception as exc:
        raise ForeignFileError(f"{str(path)!r} is not a readable HDF5 file ({exc})") from None


def looks_like_ours(path: Path) -> bool:
    """An HDF5 file holding a trajmem header slot near its start, even where HDF5 can no longer
    open it (a truncated or damaged memory, as opposed to somebody else's file)."""
    try:
        with open(path, "rb") as f:
            head = f.read(4 << 20)
    except OSError:
        return False
    return head.startswith(b"\x89HDF\r\n\x1a\n") and _MAGIC in head


def read_header(path: Path) -> tuple[Header, Any]:
    """The valid header with the highest sequence number, and the open h5py file."""
    f = _open(path)
    try:
        fmt = f.attrs.get("trajmem_format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode(errors="replace")
        if fmt != FORMAT_NAME or "header" not in f:
            raise ForeignFileError(f"{str(path)!r} is an HDF5 file but not a trajmem memory")
        slots = f["header"][()]
        if slots.ndim != 2 or slots.shape[0] != 2:
            raise CorruptedFileError(f"{str(path)!r}: the header dataset has shape {slots.shape}")
        found = [s for s in (_unpack(slots[0]), _unpack(slots[1])) if s is not None]
        if not found:
            raise CorruptedFileError(f"{str(path)!r}: both header copies are corrupted")
        seq, body = max(found, key=lambda s: s[0])
        header = Header.from_json(body, repr(str(path)))
        if header.seq != seq:
            raise CorruptedFileError(f"{str(path)!r}: header sequence numbers disagree")
        header.check(repr(str(path)))
        return header, f
    except Exception:
        f.close()
        raise


def _dataset_path(name: str) -> str:
    return name  # "meta/<col>" makes a group "meta", as intended


N_ROWS = "n_rows"
N_ROWS_AT = "trajmem_n_rows_at"


def write_new(path: Path, header: Header, arrays: dict[str, tuple[np.ndarray, str]], reserve: int) -> None:
    """Write a complete memory file at ``path`` (a temporary sibling is renamed into place)."""
    import h5py

    atomic.remove_stale_temps(path)
    slot = max(1 << 16, 4 * len(header.to_json()) + (1 << 14))
    # random sentinels mark where the values of the n_rows attributes (and of their offsets) lie
    rng = np.random.default_rng()
    mark, mark_at = (np.int64(rng.integers(1 << 62, 1 << 63, dtype=np.int64)) for _ in range(2))

    def write(tmp_path: Path) -> None:
        with h5py.File(tmp_path, "w", libver="earliest", locking=False) as f:
            f.attrs["trajmem_format"] = FORMAT_NAME
            f.attrs["trajmem_format_version"] = FORMAT_VERSION
            f.attrs.create(N_ROWS, mark, dtype="<i8")
            f.attrs.create(N_ROWS_AT, np.full(len(arrays) + 1, mark_at, np.int64), dtype="<i8")
            hdr = f.create_dataset("header", shape=(2, slot), dtype=np.uint8, track_times=False)
            packed = _pack(header, slot)
            hdr[0] = packed
            hdr[1] = packed
            for name, (arr, kind) in arrays.items():
                cap = len(arr) + reserve
                dtype = h5py.string_dtype("utf-8", arr.dtype.itemsize) if kind == "utf8" else arr.dtype
                dset = f.create_dataset(
                    _dataset_path(name),
                    shape=(cap, *arr.shape[1:]),
                    dtype=dtype,
                    track_times=False,  # no fill value: the reserved room stays sparse
                )
                dset.attrs.create(N_ROWS, mark, dtype="<i8")
                # contiguous, unfiltered, allocated: memory-mappable at a fixed offset
                step = max(1, (64 << 20) // max(arr[:1].nbytes, 1))
                for s in range(0, len(arr), step):
                    e = min(s + step, len(arr))
                    dset[s:e] = arr[s:e].astype(dtype) if kind == "utf8" else arr[s:e]
        _place_n_rows(tmp_path, mark, mark_at, len(arrays) + 1, header.n)

    atomic.write_file(path, write)


def _find(buf: Any, value: np.int64, ranges: list[tuple[int, int]] | None = None) -> list[int]:
    """Every byte offset of the little-endian int64 ``value`` in ``buf`` (within ``ranges``
    ``[(start, stop), ...]`` if given)."""
    pat = np.int64(value).astype("<i8").tobytes()
    out = []
    for lo, hi in ranges if ranges is not None else [(0, len(buf))]:
        i = buf.find(pat, lo, hi)
        while i >= 0:
            out.append(i)
            i = buf.find(pat, i + 1, hi)
    return out


def _outside_data(path: Path, size: int) -> list[tuple[int, int]]:
    """The byte ranges of the file that hold no dataset's raw data (HDF5's headers, attributes
    and free space): where an attribute's value can lie. A multi-GB key matrix is not scanned."""
    with h5file(path, "r") as f:
        spans = []
        for name in _all_datasets(f):
            d = f[name]
            off = d.id.get_offset()
            if off is not None:
                spans.append((int(off), int(off) + int(d.id.get_storage_size())))
    out, at = [], 0
    for lo, hi in sorted(spans):
        if lo > at:
            out.append((at, lo))
        at = max(at, hi)
    if at < size:
        out.append((at, size))
    return out


def _place_n_rows(path: Path, mark: np.int64, mark_at: np.int64, count: int, n: int) -> None:
    """Replace the sentinels of a freshly written (not yet renamed) file: every ``n_rows``
    value becomes ``n`` and ``trajmem_n_rows_at`` their byte offsets. Where the file's layout
    does not show exactly the expected sentinels, the attributes are removed instead. Only the
    bytes outside the datasets' raw data are scanned (through a memory map)."""
    import mmap

    ranges = _outside_data(path, path.stat().st_size)
    with open(path, "r+b") as fh, mmap.mmap(fh.fileno(), 0) as mm:
        at, where = _find(mm, mark, ranges), _find(mm, mark_at, ranges)
        fine = (
            len(at) == count and where == list(range(where[0], where[0] + 8 * count, 8)) if where else False
        )
        if fine:
            for off in at:
                mm[off : off + 8] = np.int64(n).astype("<i8").tobytes()
            mm[where[0] : where[0] + 8 * count] = np.asarray(at, "<i8").tobytes()
            mm.flush()
    if fine:
        with h5file(path, "r") as f:
            fine = int(f.attrs[N_ROWS]) == n and [int(x) for x in f.attrs[N_ROWS_AT]] == at
    if not fine:  # never leave a sentinel an h5py user could read as a row count
        _drop_n_rows(path)


def _drop_n_rows(path: Path) -> None:

    with h5file(path, "r+") as f:
        for obj in [f, *(f[k] for k in _all_datasets(f))]:
            for name in (N_ROWS, N_ROWS_AT):
                if name in obj.attrs:
                    del obj.attrs[name]


def _all_datasets(f) -> list[str]:
    import h5py

    names: list[str] = []
    f.visititems(lambda k, v: names.append(k) if isinstance(v, h5py.Dataset) else None)
    return names


def _n_rows_values(f) -> list[int]:
    """The ``n_rows`` values an h5py reader sees now: the root's and every dataset's."""
    return [int(obj.attrs[N_ROWS]) for obj in [f, *(f[k] for k in _all_datasets(f))] if N_ROWS in obj.attrs]


def _update_n_rows(fd: int, f, old_n: int, n: int) -> None:
    """Write ``n`` over the ``n_rows`` values at their recorded offsets, each only where it
    holds ``old_n`` or a value an h5py reader sees there now (a stale one, left by a crash
    between commit and this write or by another h5py handle); anything else is left alone."""
    offsets = [int(x) for x in np.atleast_1d(f.attrs.get(N_ROWS_AT, np.zeros(0, np.int64)))]
    seen = {np.int64(v).astype("<i8").tobytes() for v in {old_n, *_n_rows_values(f)}}
    for off in offsets:
        if os.pread(fd, 8, off) in seen:
            os.pwrite(fd, np.int64(n).astype("<i8").tobytes(), off)


def n_rows_current(path: Path, n: int) -> bool:
    """Whether every ``n_rows`` attribute of the file says ``n`` (or there are none)."""
    with _open(path) as f:
        return all(v == n for v in _n_rows_values(f))


def repair_n_rows(path: Path, n: int) -> bool:
    """Make every ``n_rows`` attribute say ``n`` through the recorded offsets; ``False`` where
    that is not possible (the attributes moved: an h5py user re-assigned one), so the caller
    rewrites the file."""
    if n_rows_current(path, n):
        return True
    if not hasattr(os, "pwrite"):
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        with _open(path) as fh:
            _update_n_rows(fd, fh, n, n)
        os.fsync(fd)
    finally:
        os.close(fd)
    return n_rows_current(path, n)


def _offsets(f, header: Header, where: str) -> dict[str, tuple[int, int, np.dtype, tuple[int, ...]]]:
    """(byte offset, capacity rows, dtype, row shape) of every array, checked against the header."""
    out = {}
    for name, spec in header.arrays.items():
        if _dataset_path(name) not in f:
            raise CorruptedFileError(f"{where}: array {name!r} is missing")
        d = f[_dataset_path(name)]
        if d.dtype != np.dtype(spec.dtype) or tuple(d.shape[1:]) != spec.row_shape or d.shape[0] < header.n:
            raise CorruptedFileError(
                f"{where}: array {name!r} is {d.dtype}{d.shape}, the header says "
                f"{spec.dtype} rows of {spec.row_shape} x {header.n}"
            )
        if d.chunks is not None or d.compression is not None:
            raise CorruptedFileError(f"{where}: array {name!r} is chunked or filtered")
        off = d.id.get_offset()
        if off is None:
            raise CorruptedFileError(f"{where}: array {name!r} has no storage")
        out[name] = (int(off), int(d.shape[0]), d.dtype, tuple(d.shape[1:]))
    return out


def read_arrays(path: Path, *, mmap: bool) -> tuple[Header, dict[str, np.ndarray]]:
    """Header and the first ``n`` rows of every array; keys memory-mapped when asked.

    The memory map is made from the very file HDF5 opened (same inode), so a writer that
    replaces the file in between cannot hand this reader another file's bytes.
    """
    where = repr(str(path))
    for _ in range(5):
        try:
            fh = open(path, "rb")
        except FileNotFoundError:
            raise StorageError(f"memory file {str(path)!r} does not exist") from None
        try:
            header, f = read_header(path)
            try:
                if os.fstat(f.id.get_vfd_handle()).st_ino != os.fstat(fh.fileno()).st_ino:
                    continue  # replaced between the two opens: read the new file
                return header, _read_open(f, fh, header, where, mmap)
            finally:
                f.close()
        finally:
            fh.close()
    raise StorageError(f"{where} kept being replaced while it was read; try again")


def _read_open(f, fh, header: Header, where: str, mmap: bool) -> dict[str, np.ndarray]:
    try:
        offsets = _offsets(f, header, where)
        size = os.fstat(fh.fileno()).st_size
        for name, (off, _cap, dt, rs) in offsets.items():
            need = off + header.n * int(np.prod(rs, dtype=np.int64)) * dt.itemsize
            if need > size:
                raise TruncatedFileError(
                    f"{where} is truncated: array {name!r} needs {need} bytes, the file has {size}"
                )
        arrays: dict[str, np.ndarray] = {}
        for name, (off, _cap, dt, rs) in offsets.items():
            if name == "keys" and mmap:
                mm = np.memmap(fh, dtype=dt, mode="r", offset=off, shape=(header.n, *rs))
                arrays[name] = attach_twin(mm, fh.fileno(), int(off))  # gathers without read-ahead
            else:
                arrays[name] = f[_dataset_path(name)][: header.n]
        return arrays
    except StorageError:
        raise
    except Exception as exc:
        raise CorruptedFileError(f"{where}: cannot read the arrays ({exc!r})") from None


def append(path: Path, old: Header, new: Header, arrays: dict[str, tuple[np.ndarray, str]]) -> bool:
    """Append rows ``old.n..`` in place. Returns False (nothing written) when the reserved room,
    a string width or the header slot is too small, so the caller must rewrite the file."""
    if not hasattr(os, "pwrite"):  # Windows: no positional writes, so the file is rewritten
        return False
    where = repr(str(path))
    header, f = read_header(path)
    try:
        if header.seq != old.seq or header.lineage != old.lineage:
            return False
        offsets = _offsets(f, header, where)
        slot_bytes = f["header"].shape[1]
    finally:
        f.close()
    for name, (arr, _) in arrays.items():
        if name not in offsets or offsets[name][1] < len(arr) or offsets[name][3] != arr.shape[1:]:
            return False
        if offsets[name][2] != arr.dtype:  # e.g. longer strings than the stored width
            return False
    try:
        packed = _pack(new, slot_bytes)
    except ValueError:
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        for name, (arr, _) in arrays.items():
            off, _, dt, rs = offsets[name]
            row = int(np.prod(rs, dtype=np.int64)) * dt.itemsize
            tail = np.ascontiguousarray(arr[old.n :], dtype=dt)
            os.pwrite(fd, tail.tobytes(), off + old.n * row)
        os.fsync(fd)
        with _open(path) as fh:
            hdr_off = fh["header"].id.get_offset()
        # the slot not holding the current header first, then the other: one is always valid
        cur = 0 if _slot_seq(path, 0) == header.seq else 1
        for slot in (1 - cur, cur):
            os.pwrite(fd, packed.tobytes(), hdr_off + slot * slot_bytes)
            os.fsync(fd)
        with _open(path) as fh:
            _update_n_rows(fd, fh, old.n, new.n)
        os.fsync(fd)
    finally:
        os.close(fd)
    # the rows are committed; an n_rows that could not be set in place makes the caller rewrite
    return n_rows_current(path, new.n)


def _slot_seq(path: Path, slot: int) -> int | None:
    with _open(path) as f:
        got = _unpack(f["header"][slot])
    return None if got is None else got[0]
