"""The contract every index keeps: the :class:`Index` protocol, its per-call search
parameters and the shortlists it returns.

An index never decides a result: it proposes, per query, a shortlist of rows that holds the
exact top-K, and the memory re-scores the shortlist canonically (docs/conventions.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError
from .filters import RowFilter

__all__ = [
    "Capabilities",
    "capabilities",
    "Index",
    "SearchParams",
    "FlatParams",
    "IVFParams",
    "HNSWParams",
    "Shortlists",
    "RowFilter",
    "as_params",
]


@dataclass(frozen=True, kw_only=True)
class SearchParams:
    """Per-call parameters of an approximate index (FAISS's ``SearchParameters`` model: one
    keyword-only object per call; nothing shared changes).

    ``alpha``: the shortlist holds ``ceil(alpha·K)`` rows (``None``: the index's own)."""

    alpha: float | None = None

    def __post_init__(self) -> None:
        a = self.alpha
        if a is not None and (isinstance(a, bool) or not isinstance(a, (int, float)) or not a >= 1):
            raise ConfigError(f"alpha must be a number >= 1, got {a!r}")


def _positive(name: str, v: object) -> None:
    if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
        raise ConfigError(f"{name} must be a positive integer, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class FlatParams(SearchParams):
    """The exact index's: ``chunk_rows``, the rows scored at once (memory-bounded; results never
    depend on it). It takes no ``alpha``: there is no shortlist to widen."""

    chunk_rows: int | None = None

    def __post_init__(self) -> None:
        if self.alpha is not None:
            raise ConfigError(f"the flat index is exact: it takes no alpha, got {self.alpha!r}")
        _positive("chunk_rows", self.chunk_rows)


@dataclass(frozen=True, kw_only=True)
class IVFParams(SearchParams):
    """An IVF index's: ``nprobe`` inverted lists visited per query."""

    nprobe: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive("nprobe", self.nprobe)


@dataclass(frozen=True, kw_only=True)
class HNSWParams(SearchParams):
    """An HNSW index's: ``ef_search``, the size of the search's candidate list."""

    ef_search: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive("ef_search", self.ef_search)


class Shortlists(list):
    """Per-query candidate rows (a list of int64 arrays), as :meth:`Index.shortlists` returns
    them, optionally with ``likely``: per query a bool array marking the rows the index expects
    in the top-K (the shortlist hint). The canonical re-score scores those in float64 at once
    instead of passing them through its float32 prefilter first; a wrong hint costs time,
    never a result."""

    likely: list[np.ndarray] | None = None
    #: the same rows as one ``(B, m)`` int64 matrix, where every query has ``m`` of them (a
    #: FAISS search): the re-score then takes the whole batch at once (``None`` otherwise)
    matrix: np.ndarray | None = None

    @classmethod
    def from_matrix(cls, rows: np.ndarray, likely: np.ndarray | None = None) -> Shortlists:
        """Shortlists of ``rows (B, m)`` (each query's row a view of it), with ``likely (m,)``
        (one mask for every query) where given."""
        rows = np.ascontiguousarray(rows, np.int64)
        out = cls(rows)
        out.matrix = rows
        if likely is not None:
            out.likely = [likely] * len(rows)
        return out


@dataclass(frozen=True)
class Capabilities:
    """What an index promises (FAISS's ``is_trained``/``ntotal`` flags in spirit: read, never
    guessed from a class name).

    ``exact``: its shortlists always hold the exact top-K, so results equal the flat index's
    (``False``: approximate, with a recall below 1 possible). ``persists``: it has a file form
    (:meth:`~trajmem.TrajectoryMemory.save_index`; otherwise it is rebuilt). ``device``: where
    it scores (``"cpu"``, ``"cuda:0"``). ``precision``: what its scan computes in before the
    memory's canonical re-score (``"float32"``, ``"bfloat16"``, ``"quantized"``; results are
    canonical float64 scores whatever it is). ``native``: that precision runs in the hardware's
    own instructions (``False``: emulated, e.g. bf16 on a CPU without AVX-512 BF16 or AMX —
    correct but slower than float32)."""

    exact: bool
    persists: bool
    device: str = "cpu"
    precision: str = "float32"
    native: bool = True


#: what an index that declares nothing is assumed to promise: nothing beyond the protocol
UNDECLARED = Capabilities(exact=False, persists=False)


def capabilities(index: object) -> Capabilities:
    """``index.capabilities`` where it declares them (every built-in index does), else
    :data:`UNDECLARED` (approximate, no file form: a user's index keeps working unchanged)."""
    caps = getattr(index, "capabilities", None)
    if caps is None:
        return UNDECLARED
    if not isinstance(caps, Capabilities):
        raise ConfigError(f"{index!r}.capabilities must be a Capabilities, got {type(caps).__name__}")
    return caps


@runtime_checkable
class Index(Protocol):
    """A structure that finds, for each query, a shortlist containing its exact top-K.

    ``params_type``: the :class:`SearchParams` class its searches take (``None``: none).
    ``shortlists(queries32 (B, d) float32 unit rows, k, row_filter=, params=)`` returns
    :class:`Shortlists` (``B`` int64 row arrays, each holding the top-``k`` after
    ``row_filter``; ``likely`` optional). An index may also declare its
    :class:`Capabilities` as ``capabilities`` (read through :func:`capabilities`)."""

    @property
    def name(self) -> str: ...

    @property
    def params_type(self) -> type[SearchParams] | None: ...

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists: ...


def as_params(index: Any, name: str, params: SearchParams | Mapping[str, Any] | None) -> SearchParams | None:
    """``params`` as the :class:`SearchParams` that index ``name`` takes: an instance of its
    ``params_type`` as is, a mapping converted to it (unknown fields refused by name)."""
    if params is None:
        return None
    kind = getattr(index, "params_type", None)
    if kind is None:
        raise ConfigError(f"index {name!r} takes no search parameters, got {params!r}")
    if isinstance(params, SearchParams):
        if not isinstance(params, kind):
            raise ConfigError(
                f"index {name!r} takes {kind.__name__}, got {type(params).__name__}: {params!r}"
            )
        return params
    if not isinstance(params, Mapping):
        raise ConfigError(
            f"params must be a {kind.__name__} (or a mapping of its fields), got {type(params).__name__}"
        )
    takes = sorted(f.name for f in fields(kind))
    bogus = sorted(set(params) - set(takes))
    if bogus:
        raise ConfigError(f"index {name!r} takes no search parameter {bogus}; it takes {takes}")
    return kind(**params)
