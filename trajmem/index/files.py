"""Index files beside a memory, bound to the checksum of its keys.

``memory.h5`` keeps its indexes in ``memory.h5.indexes/``: per index one data file (FAISS's own
format for FAISS indexes, a pickle-free ``.npz`` for the reduced index) and a JSON sidecar
written after it, holding the spec, the build parameters, the digest of the keys it was built
over and the data file's CRC-32C. An index whose keys digest or parameters differ from the
memory's is stale and rebuilt; a damaged data file is rebuilt too. Writes go to a temporary
sibling and are renamed into place, so a crash leaves the old index or the new one.
"""

from __future__ import annotations

import hashlib
import json
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..storage import atomic
from ..storage.schema import BLOCK_BYTES, crc32c, make_sidecar, sidecar_matches


def keys_digest(keys: np.ndarray) -> str:
    """SHA-256 over the shape and the CRC-32C of every 8 MB block of ``keys (N, d)``."""
    rows = max(1, BLOCK_BYTES // max(1, keys.shape[1] * keys.itemsize))
    h = hashlib.sha256(f"{keys.shape}{keys.dtype}".encode())
    for s in range(0, len(keys), rows):
        h.update(crc32c(np.ascontiguousarray(keys[s : s + rows])).to_bytes(4, "little"))
    return h.hexdigest()


def default_directory(memory_path: Path) -> Path:
    return Path(str(memory_path) + ".indexes")


def _slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", spec).strip("_")


def _file_crc(path: Path) -> int:
    with open(path, "rb") as f:
        return crc32c(np.frombuffer(f.read(), np.uint8))


def _canonical(params: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(params, sort_keys=True, default=str))


def load_index(directory: Path, spec: str, digest: str, params: dict[str, Any]) -> Any:
    """The saved index ``spec`` if it was built over keys of ``digest`` with ``params``;
    ``None`` when it is absent, stale or damaged (the caller rebuilds it)."""
    side = directory / f"{_slug(spec)}.json"
    if not side.exists():
        return None
    try:
        meta = json.loads(side.read_text())
        data = directory / meta["file"]
        fresh = sidecar_matches(meta, spec=spec, digest=digest, params=_canonical(params))
        if not fresh:
            return None
        if _file_crc(data) != meta["crc32c"]:
            warnings.warn(f"index file {data} is damaged (checksum mismatch); rebuilding it", stacklevel=3)
            return None
        return _read(spec, data, meta)
    except (OSError, ValueError, KeyError) as exc:
        warnings.warn(
            f"index files of {spec!r} in {directory} are unreadable ({exc}); rebuilding", stacklevel=3
        )
        return None


def save_index(directory: Path, spec: str, index: Any, digest: str, params: dict[str, Any]) -> None:
    """Save the index file and its sidecar under the sidecar's writer lock, so that threads and
    processes adding the same index never interleave one's file with another's sidecar."""
    from ..storage.lock import writer_lock

    directory.mkdir(parents=True, exist_ok=True)
    with writer_lock(directory / f"{_slug(spec)}.json"):
        _save_index(directory, spec, index, digest, params)


def _save_index(directory: Path, spec: str, index: Any, digest: str, params: dict[str, Any]) -> None:
    from .faiss_index import FaissIndex
    from .reduced import ReducedIndex

    if isinstance(index, FaissIndex):
        data = directory / f"{_slug(spec)}.faiss"
        import faiss

        atomic.write_file(data, lambda p: faiss.write_index(index.index, str(p)))
        extra = {"factory": index.factory, "alpha": index.alpha}
    elif isinstance(index, ReducedIndex):
        data = directory / f"{_slug(spec)}.npz"

        def write(p: Path) -> None:
            with open(p, "wb") as f:
                np.savez(f, mean=index.mean, components=index.components, z=index.z)

        atomic.write_file(data, write)
        extra = {"alpha": index.alpha, "tuning": list(index.tuning)}
    else:
        return  # other indexes are cheap to rebuild and are not saved
    meta = make_sidecar(
        spec=spec, params=_canonical(params), digest=digest, file=data.name, crc=_file_crc(data), extra=extra
    )
    side = directory / f"{_slug(spec)}.json"
    atomic.write_text(side, json.dumps(meta, indent=1))


def _read(spec: str, data: Path, meta: dict[str, Any]):
    if spec.startswith("faiss:"):
        from .faiss_index import FaissIndex, _faiss

        return FaissIndex(factory=meta["factory"], index=_faiss().read_index(str(data)), alpha=meta["alpha"])
    from .reduced import ReducedIndex

    with np.load(data, allow_pickle=False) as z:
        return ReducedIndex(
            mean=z["mean"],
            components=z["components"],
            z=z["z"],
            alpha=float(meta["alpha"]),
            tuning=tuple(meta.get("tuning", ())),
        )
