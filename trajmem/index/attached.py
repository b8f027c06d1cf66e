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
        self._built: dict[str, tuple[str, dict[str, Any]]] = {}  # name -> (spec, build params)

    def names(self) -> list[str]:
        return ["flat", *self._items]

    def add(
        self,
        spec: str,
        keys: np.ndarray,
        *,
        name: str | None,
        load_from: Path | None,
        save_to: Path | None,
        params: dict[str, Any],
    ) -> Index:
        """Build (or, from ``load_from``, load a saved copy built over the same ``keys`` with
        the same ``params``) an index of kind ``spec``, attach it under ``name`` and, where
        ``save_to`` is given, save it there unless it was loaded from there."""
        from .registry import build_index

        name = spec if name is None else str(name)
        if name == "flat":
            raise ConfigError("'flat' is the built-in exact index; give the new index another name")
        idx: Index | None = None
        if load_from is not None:
            from .files import keys_digest, load_index

            idx = load_index(load_from, spec, keys_digest(keys), params)
        loaded = idx is not None
        if idx is None:
            idx = build_index(spec, keys, params)
        self._items[name] = (idx, len(keys))
        self._built[name] = (spec, dict(params))
        if save_to is not None and not (loaded and load_from == save_to):
            self.save(name, keys, save_to)
        return idx

    def spec_of(self, name: str) -> str:
        """The spec the index ``name`` was built from."""
        if name not in self._built:
            raise ConfigError(f"no index {name!r} on this memory (have {self.names()})")
        return self._built[name][0]

    def save(self, name: str, keys: np.ndarray, folder: Path) -> Path:
        """Write the attached index ``name`` (built over ``keys``) to ``folder``; the folder."""
        from .files import keys_digest, save_index

        if name not in self._built:
            raise ConfigError(f"no index {name!r} on this memory to save (have {self.names()})")
        idx = self.get(name, keys, None)
        spec, params = self._built[name]
        save_index(folder, spec, idx, keys_digest(keys), params)
        return folder

    def drop(self, name: str) -> None:
        if name not in self._items:
            raise ConfigError(f"no index {name!r} on this memory (have {self.names()})")
        del self._items[name]
        self._built.pop(name, None)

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
