"""Saving and loading a memory: what :meth:`TrajectoryMemory.save` and
:meth:`~trajmem.TrajectoryMemory.load` do between the memory and storage.

The memory hands storage a plain :class:`~trajmem.storage.MemoryRecord` and the origin it was
loaded from or last saved to; storage never touches a memory (docs/design/persistence.md). On
load, the header's encoder claim is checked here, in the memory layer: storage knows no encoders.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from .errors import StorageError

if TYPE_CHECKING:
    from .memory import TrajectoryMemory
    from .storage import MemoryRecord, Origin

M = TypeVar("M", bound="TrajectoryMemory")

#: encoders a load rebuilds from the header alone to check the keys against (no weights needed)
REBUILDABLE = ("trajmem.encoders.FourierEncoder", "trajmem.encoders.CoordinateEncoder")
#: rows re-encoded on load, and how far a re-encoded key may lie from the stored one
CLAIM_SAMPLE_ROWS = 64
CLAIM_TOLERANCE = 1e-4


def check_encoder_claim(mem: TrajectoryMemory, where: str) -> None:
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


def record_of(mem: TrajectoryMemory) -> MemoryRecord:
    """The plain record of ``mem``'s current snapshot that storage writes."""
    from .storage import MemoryRecord

    return MemoryRecord(
        keys=mem.keys,
        trajectories=mem.trajectories,
        ids=mem.ids,
        metadata=mem.metadata,
        counts=mem.counts,
        fingerprint=mem.fingerprint,
        latent_shape=mem.latent_shape,
        normalization=mem.normalization,
        encoder_config=mem.encoder_config,
    )


def save_memory(
    mem: TrajectoryMemory,
    path: str | Path,
    origins: dict[Path | str, Origin],
    *,
    reserve: int | None,
    storage_options: dict[str, Any] | None,
    overwrite: bool,
) -> Origin | None:
    """Write ``mem`` to ``path`` through storage, given the ``origins`` it remembers (path →
    the version it last read or wrote there); the new origin (``None`` for fsspec URLs)."""
    from .storage import resolved_path, save

    return save(
        record_of(mem),
        path,
        origin=origins.get(resolved_path(path)),
        reserve=reserve,
        storage_options=storage_options,
        overwrite=overwrite,
    )


def load_record(
    path: str | Path, *, mmap: bool | None, verify: bool, storage_options: dict[str, Any] | None
) -> tuple[MemoryRecord, Origin | None]:
    """The record at ``path`` and its origin (storage's :func:`~trajmem.storage.load`)."""
    from .storage import load

    return load(path, mmap=mmap, verify=verify, storage_options=storage_options)


def check_loaded(build: Callable[[], M], path: str | Path) -> M:
    """``build()`` — the memory made from a loaded record — with inconsistent arrays turned into
    a :class:`~trajmem.storage.CorruptedFileError` naming ``path``, and the header's encoder
    claim checked (:func:`check_encoder_claim`)."""
    from .storage import CorruptedFileError

    try:
        mem = build()
    except StorageError:
        raise
    except Exception as exc:
        raise CorruptedFileError(f"{str(path)!r}: the arrays are inconsistent ({exc})") from None
    check_encoder_claim(mem, repr(str(path)))  # the memory layer: storage knows no encoders
    return mem
