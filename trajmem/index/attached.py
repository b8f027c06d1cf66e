"""The indexes attached to one memory, each bound to the keys it was built over."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from .base import Index
from .flat import FlatIndex


class AttachedIndexes:
    """Named indexes of a memory (``"flat"`` is built in), each with the row count it was built
    over: an index is refused once the memory has grown past it (stale)."""

    def __init__(self) -> None:
        self._items: dict[str, tuple[Index, int]] = {}

    def names(self) -> list[str]:
        return ["flat", *self._items]

    def add(
        self,
        spec: str,
        keys: np.ndarray,
        *,
        name: str | None,
        folder: Path | None,
        params: dict[str, Any],
    ) -> Index:
        """Build (or, from ``folder``, load a saved copy built over the same ``keys`` with the
        same ``params``) an index of kind ``spec`` and attach it under ``name``."""
        from .registry import build_index

        name = spec if name is None else str(name)
        if name == "flat":
            raise ConfigError("'flat' is the built-in exact index; give the new index another name")
        digest: str | None = None
        idx: Index | None = None
        if folder is not None:
            from .files import keys_digest, load_index

            digest = keys_digest(keys)
            idx = load_index(folder, spec, digest, params)
        if idx is None:
            idx = build_index(spec, keys, params)
            if folder is not None and digest is not None:
                from .files import save_index

                save_index(folder, spec, idx, digest, params)
        self._items[name] = (idx, len(keys))
        return idx

    def drop(self, name: str) -> None:
        if name not in self._items:
            raise ConfigError(f"no index {name!r} on this memory (have {self.names()})")
        del self._items[name]

    def get(self, name: str, keys: np.ndarray, chunk_rows: int | None) -> Index:
        """The index ``name`` for a search over ``keys`` (the memory's current snapshot)."""
        if name == "flat":
            return FlatIndex(keys, chunk_rows=chunk_rows)
        if name not in self._items:
            raise ConfigError(
                f"no index {name!r} on this memory (have {self.names()}); add it with add_index"
            )
        idx, n = self._items[name]
        if n != len(keys):
            raise ConfigError(
                f"index {name!r} was built over {n} rows but the memory now has {len(keys)}: "
                "it is stale, rebuild it with add_index"
            )
        return idx
