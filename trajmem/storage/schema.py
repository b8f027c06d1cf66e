"""The self-describing formats of trajmem, in one place: the memory header (whatever the
container, HDF5 or zarr v3), the index sidecar and the sharded-memory manifest.

**Memory.**
A memory is the arrays ``keys (N, T·D)`` float32, ``trajectories (N, T, 3)`` float32,
``ids (N,)`` int64, optional ``counts (N,)`` int64 and metadata columns ``meta/<name> (N,)``
(numbers, booleans, or strings: HDF5 fixed-width UTF-8 strings, zarr ``(N, W)`` uint32 code
points; HDF5 files written before strings were HDF5 strings hold code points and still load),
plus a JSON header
that describes them: format name and version, encoder config and fingerprint, latent shape,
normalisation, key dtype, trajmem version, a lineage id and sequence number, and a CRC-32C
of every block of rows of every array.

**Index sidecar** (``<memory>.indexes/<slug>.json``, :mod:`trajmem.index.files`): format
``trajmem-index`` version 1, the index spec, its build parameters, the digest of the keys it
was built over, its data file's name and CRC-32C, the trajmem version, and the index's own
facts (alpha, FAISS factory, tuning).

**Shard manifest** (``<root>/manifest.json``, :mod:`trajmem.sharded`): format
``trajmem-sharded`` version 2: encoder fingerprint and configuration, ``n``, latent shape and
normalisation (so that opening a sharded memory reads no shard), and the shards (path, row
range, SHA-256 of their trajectories). Version 1 (no latent shape or normalisation) is still
read.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import StorageError

FORMAT_NAME = "trajmem.memory"
FORMAT_VERSION = 1
CHECKSUM = "crc32c"
#: Rows per checksum block aim at this many bytes of the widest array (the keys).
BLOCK_BYTES = 8 << 20


class UnsupportedVersionError(StorageError):
    """The file was written by a newer trajmem (or a format version this one cannot read)."""


class CorruptedFileError(StorageError):
    """A checksum, a shape or a structure does not match what the header promises."""


class ForeignFileError(StorageError):
    """The path holds something that is not a trajmem memory."""


class TruncatedFileError(CorruptedFileError):
    """The file is shorter than its header says."""


def crc32c(data: Any) -> int:
    """CRC-32C of a bytes-like object or a C-contiguous array (hardware accelerated)."""
    import google_crc32c

    if isinstance(data, np.ndarray):
        data = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    return int(google_crc32c.value(memoryview(data)))


@dataclass(frozen=True)
class ArraySpec:
    """One stored array: dtype (numpy str), shape of one row, block size and block CRCs."""

    dtype: str
    row_shape: tuple[int, ...]
    block_rows: int
    checksums: tuple[int, ...]
    kind: str = "array"  # "array", "unicode" (uint32 code points) or "utf8" (fixed-width UTF-8)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["row_shape"] = list(self.row_shape)
        d["checksums"] = list(self.checksums)
        return d

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> ArraySpec:
        return ArraySpec(
            dtype=str(d["dtype"]),
            row_shape=tuple(int(x) for x in d["row_shape"]),
            block_rows=int(d["block_rows"]),
            checksums=tuple(int(x) for x in d["checksums"]),
            kind=str(d.get("kind", "array")),
        )


@dataclass(frozen=True)
class Header:
    """What a memory file says about itself (see the module docstring)."""

    n: int
    latent_shape: tuple[int, int]
    normalization: str
    fingerprint: str
    encoder_config: dict[str, Any] | None
    arrays: dict[str, ArraySpec]
    encoder_checkpoint: str | None = None
    key_dtype: str = "float32"
    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION
    trajmem_version: str = ""
    lineage: str = field(default_factory=lambda: uuid.uuid4().hex)
    seq: int = 1

    @property
    def metadata_columns(self) -> list[str]:
        return sorted(a[5:] for a in self.arrays if a.startswith("meta/"))

    @property
    def has_counts(self) -> bool:
        return "counts" in self.arrays

    @property
    def dim(self) -> int:
        return self.latent_shape[0] * self.latent_shape[1]

    @property
    def horizon(self) -> int:
        return self.arrays["trajectories"].row_shape[0]

    def to_json(self) -> str:
        d = asdict(self)
        d["latent_shape"] = list(self.latent_shape)
        d["arrays"] = {k: v.to_json() for k, v in self.arrays.items()}
        return json.dumps(d, sort_keys=True, separators=(",", ":"))

    @staticmethod
    def from_json(text: str | bytes, where: str) -> Header:
        try:
            d = json.loads(text)
        except Exception as exc:
            raise CorruptedFileError(f"{where}: the header is not valid JSON ({exc})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
            raise ForeignFileError(
                f"{where} is not a trajmem memory (format {d.get('format')!r})"
                if isinstance(d, dict)
                else f"{where} is not a trajmem memory"
            )
        version = d.get("version")
        if not isinstance(version, int) or version < 1:
            raise CorruptedFileError(f"{where}: invalid format version {version!r}")
        if version > FORMAT_VERSION:
            raise UnsupportedVersionError(
                f"{where} has format version {version}, but this trajmem reads versions up to "
                f"{FORMAT_VERSION}: upgrade trajmem to load it"
            )
        try:
            return Header(
                n=int(d["n"]),
                latent_shape=(int(d["latent_shape"][0]), int(d["latent_shape"][1])),
                normalization=str(d["normalization"]),
                fingerprint=str(d["fingerprint"]),
                encoder_config=d.get("encoder_config"),
                arrays={k: ArraySpec.from_json(v) for k, v in d["arrays"].items()},
                encoder_checkpoint=d.get("encoder_checkpoint"),
                key_dtype=str(d.get("key_dtype", "float32")),
                version=version,
                trajmem_version=str(d.get("trajmem_version", "")),
                lineage=str(d["lineage"]),
                seq=int(d["seq"]),
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise CorruptedFileError(f"{where}: the header is incomplete or malformed ({exc!r})") from None

    def check(self, where: str) -> None:
        """Consistency of the header itself (shapes, required arrays, block counts)."""
        for name in ("keys", "trajectories", "ids"):
            if name not in self.arrays:
                raise CorruptedFileError(f"{where}: the header lists no {name!r} array")
        if self.n < 1:
            raise CorruptedFileError(f"{where}: the header says the memory has {self.n} rows")
        if self.arrays["keys"].row_shape != (self.dim,):
            raise CorruptedFileError(
                f"{where}: keys rows are {self.arrays['keys'].row_shape}, latent shape says ({self.dim},)"
            )
        for name, spec in self.arrays.items():
            want = -(-self.n // spec.block_rows) if spec.block_rows > 0 else -1
            if spec.block_rows < 1 or len(spec.checksums) != want:
                raise CorruptedFileError(
                    f"{where}: array {name!r} has {len(spec.checksums)} block checksums, "
                    f"expected {want} for {self.n} rows"
                )


def block_rows_for(row_bytes: int) -> int:
    return max(1, BLOCK_BYTES // max(row_bytes, 1))


def block_checksums(arr: np.ndarray, block_rows: int, start_block: int = 0) -> list[int]:
    """CRC-32C of every block of ``block_rows`` rows, from block ``start_block`` on."""
    return [crc32c(arr[s : s + block_rows]) for s in range(start_block * block_rows, len(arr), block_rows)]


def checksums_for_append(arr: np.ndarray, old_spec: ArraySpec, n_old: int) -> list[int]:
    """Block checksums after rows were appended: the full blocks below ``n_old`` keep theirs."""
    first = n_old // old_spec.block_rows
    return list(old_spec.checksums[:first]) + block_checksums(arr, old_spec.block_rows, first)


def verify_blocks(arr: np.ndarray, spec: ArraySpec, name: str, where: str) -> None:
    got = block_checksums(arr, spec.block_rows)
    for i, (a, b) in enumerate(zip(got, spec.checksums)):
        if a != b:
            lo = i * spec.block_rows
            raise CorruptedFileError(
                f"{where}: array {name!r} is corrupted: the checksum of rows "
                f"{lo}..{lo + spec.block_rows - 1} does not match (stored {b:#010x}, read {a:#010x})"
            )


def encode_column(col: np.ndarray, strings: str = "codepoints") -> tuple[np.ndarray, str]:
    """A metadata column as stored. Unicode becomes fixed-width UTF-8 bytes ``(N,)`` ``S{W}``
    (``strings="utf8"``, kind ``"utf8"``: HDF5 strings) or ``(N, W)`` uint32 code points
    (``"codepoints"``, kind ``"unicode"``: zarr, and HDF5 files of trajmem 0.1 before this)."""
    if col.dtype.kind == "U":
        if strings == "utf8":
            raw = np.char.encode(col, "utf-8")
            width = max(1, raw.dtype.itemsize)
            return np.ascontiguousarray(raw.astype(f"S{width}")), "utf8"
        width = max(1, col.dtype.itemsize // 4)
        return np.ascontiguousarray(col.astype(f"<U{width}")).view(np.uint32).reshape(
            len(col), width
        ), "unicode"
    return np.ascontiguousarray(col), "array"


def decode_column(stored: np.ndarray, kind: str) -> np.ndarray:
    if kind == "unicode":
        width = stored.shape[1]
        return np.ascontiguousarray(stored, dtype=np.uint32).view(f"<U{width}").reshape(len(stored))
    if kind == "utf8":
        return np.char.decode(np.asarray(stored).astype(f"S{max(1, stored.dtype.itemsize)}"), "utf-8")
    return np.asarray(stored)


@dataclass(frozen=True, eq=False)
class MemoryRecord:
    """A memory as storage sees it: plain arrays and the facts of its header, nothing else.

    ``keys (N, T·D)`` float32 unit keys, ``trajectories (N, T, 3)`` float32, ``ids (N,)``
    int64, ``metadata`` columns ``(N,)``, ``counts (N,)`` int64 or ``None``; the encoder's
    ``fingerprint`` and ``encoder_config``, ``latent_shape (T, D)`` and ``normalization``.
    """

    keys: np.ndarray
    trajectories: np.ndarray
    ids: np.ndarray
    metadata: Mapping[str, np.ndarray]
    counts: np.ndarray | None
    fingerprint: str
    latent_shape: tuple[int, int]
    normalization: str
    encoder_config: dict[str, Any] | None

    def __len__(self) -> int:
        return len(self.ids)


def memory_arrays(mem: MemoryRecord, strings: str = "codepoints") -> dict[str, tuple[np.ndarray, str]]:
    """Every array of a memory as stored, with its kind (``strings``: see :func:`encode_column`)."""
    out: dict[str, tuple[np.ndarray, str]] = {
        "keys": (mem.keys, "array"),
        "trajectories": (mem.trajectories, "array"),
        "ids": (mem.ids, "array"),
    }
    if mem.counts is not None:
        out["counts"] = (mem.counts, "array")
    for name, col in mem.metadata.items():
        out[f"meta/{name}"] = encode_column(col, strings)
    return out


def make_header(mem: MemoryRecord, arrays: Mapping[str, tuple[np.ndarray, str]], **extra: Any) -> Header:
    from ..version import __version__

    specs = {}
    for name, (arr, kind) in arrays.items():
        row_bytes = int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize
        br = block_rows_for(row_bytes) if name == "keys" else block_rows_for(row_bytes * 16)
        specs[name] = ArraySpec(
            dtype=arr.dtype.str,
            row_shape=tuple(arr.shape[1:]),
            block_rows=br,
            checksums=tuple(block_checksums(arr, br)),
            kind=kind,
        )
    return Header(
        n=len(mem),
        latent_shape=mem.latent_shape,
        normalization=mem.normalization,
        fingerprint=mem.fingerprint,
        encoder_config=mem.encoder_config,
        arrays=specs,
        encoder_checkpoint=(mem.encoder_config or {}).get("checkpoint"),
        trajmem_version=__version__,
        **extra,
    )


# -- index sidecar ------------------------------------------------------------------------------
SIDECAR_FORMAT = "trajmem-index"
SIDECAR_VERSION = 1


def make_sidecar(
    *, spec: str, params: dict[str, Any], digest: str, file: str, crc: int, extra: dict[str, Any]
) -> dict[str, Any]:
    """The sidecar document of an index saved as ``file`` (its CRC-32C ``crc``)."""
    from ..version import __version__

    return {
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "spec": spec,
        "params": params,
        "keys_digest": digest,
        "file": file,
        "crc32c": crc,
        "trajmem_version": __version__,
        **extra,
    }


def sidecar_matches(meta: dict[str, Any], *, spec: str, digest: str, params: dict[str, Any]) -> bool:
    """Whether a sidecar describes an index of ``spec`` with ``params`` over keys ``digest``."""
    return (
        meta.get("format") == SIDECAR_FORMAT
        and meta.get("spec") == spec
        and meta.get("keys_digest") == digest
        and meta.get("params") == params
    )


# -- shard manifest -----------------------------------------------------------------------------
SHARDED_FORMAT = "trajmem-sharded"
SHARDED_VERSION = 2
SHARDED_READS = (1, 2)
MANIFEST = "manifest.json"


def make_manifest(
    *,
    fingerprint: str,
    encoder: dict[str, Any],
    n: int,
    latent_shape: tuple[int, int],
    normalization: str,
    shards: list[dict[str, Any]],
) -> dict[str, Any]:
    """The manifest document of a sharded memory (``shards``: path, start, stop, rows_sha256)."""
    return {
        "format": SHARDED_FORMAT,
        "version": SHARDED_VERSION,
        "fingerprint": fingerprint,
        "encoder": encoder,
        "n": int(n),
        "latent_shape": [int(latent_shape[0]), int(latent_shape[1])],
        "normalization": normalization,
        "shards": [
            {"path": s["path"], "start": s["start"], "stop": s["stop"], "rows_sha256": s["rows_sha256"]}
            for s in shards
        ],
    }


def parse_manifest(text: str, where: str) -> dict[str, Any]:
    """A manifest document read from ``text``, its format, version and shard table checked."""
    try:
        manifest = json.loads(text)
    except ValueError as exc:
        raise StorageError(f"{where} is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SHARDED_FORMAT:
        raise StorageError(f"{where} is not a trajmem sharded-memory manifest")
    try:
        version = int(manifest.get("version", -1))
    except (TypeError, ValueError):
        version = -1
    if version not in SHARDED_READS:
        raise UnsupportedVersionError(
            f"{where}: manifest version {manifest.get('version')!r} is not one this trajmem reads "
            f"{SHARDED_READS}"
        )
    if version >= 2:
        try:
            ls = manifest["latent_shape"]
            manifest["latent_shape"] = [int(ls[0]), int(ls[1])]
            if not isinstance(manifest["normalization"], str):
                raise TypeError("normalization is not a string")
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise StorageError(
                f"{where}: the manifest's latent shape or normalisation is bad ({exc!r})"
            ) from None
    check_manifest(manifest, where)
    return manifest


def check_manifest(manifest: dict, where: str) -> None:
    """The shards of a manifest tile rows ``0 … n`` exactly once, each named once; anything
    else is refused by name (a shard listed twice would return its rows twice, a gap would
    silently lose rows)."""
    try:
        n = int(manifest["n"])
        shards = list(manifest["shards"])
        spans = [(int(s["start"]), int(s["stop"]), str(s["path"])) for s in shards]
        fp = manifest["fingerprint"]
    except (KeyError, TypeError, ValueError) as exc:
        raise StorageError(f"{where}: the manifest is incomplete ({exc!r})") from None
    if not isinstance(fp, str) or not fp:
        raise StorageError(f"{where}: the manifest names no encoder fingerprint")
    if not spans:
        raise StorageError(f"{where}: the manifest lists no shard")
    paths = [p for _, _, p in spans]
    twice = sorted({p for p in paths if paths.count(p) > 1})
    if twice:
        raise StorageError(f"{where}: shard(s) {twice} are listed more than once")
    at = 0
    for start, stop, path in sorted(spans):
        if start != at:
            what = f"rows {at}..{start - 1} are in no shard" if start > at else f"rows {start}.. overlap"
            raise StorageError(f"{where}: {what} (shard {path} starts at {start})")
        if stop <= start or "/" in path or path.startswith("."):
            raise StorageError(f"{where}: shard entry {path!r} ({start}..{stop}) is invalid")
        at = stop
    if at != n:
        raise StorageError(f"{where}: the shards cover rows 0..{at - 1}, the manifest says n = {n}")
