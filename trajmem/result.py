"""Typed search results (never bare tuples, never ``-1`` placeholder rows)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, eq=False)
class Candidates:
    """The K candidates of one query: ``ids (K,)``, ``scores (K,)`` descending,
    ``trajectories (K, T, 3)``, metadata columns ``(K,)`` and duplicate counts ``(K,)``."""

    ids: np.ndarray
    scores: np.ndarray
    trajectories: np.ndarray
    metadata: dict[str, np.ndarray] = field(default_factory=dict)
    counts: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class SearchResult:
    """Top-K of a batch of B queries.

    ``ids (B, K)`` int64 memory ids; ``scores (B, K)`` float32 canonical cosine, descending,
    ties by ascending id; ``trajectories (B, K, T, 3)`` float32 candidate geometry;
    ``metadata`` maps each memory column to ``(B, K)``; ``counts (B, K)`` the number of
    recorded trajectories each candidate stands for (``None`` without deduplication);
    ``rows (B, K)`` the candidates' row numbers in the memory searched; ``fingerprint`` the
    encoder of the memory.
    """

    ids: np.ndarray
    scores: np.ndarray
    trajectories: np.ndarray
    rows: np.ndarray
    fingerprint: str
    metadata: dict[str, np.ndarray] = field(default_factory=dict)
    counts: np.ndarray | None = None

    def __len__(self) -> int:
        return self.ids.shape[0]

    def __repr__(self) -> str:
        meta = f", metadata={sorted(self.metadata)}" if self.metadata else ""
        counts = ", counts" if self.counts is not None else ""
        fp = self.fingerprint[:20]
        return f"SearchResult(queries={len(self)}, k={self.k}, fingerprint={fp!r}{meta}{counts})"

    @property
    def k(self) -> int:
        return self.ids.shape[1]

    def __getitem__(self, b: int) -> Candidates:
        return Candidates(
            ids=self.ids[b],
            scores=self.scores[b],
            trajectories=self.trajectories[b],
            metadata={c: v[b] for c, v in self.metadata.items()},
            counts=None if self.counts is None else self.counts[b],
        )

    def __iter__(self):
        return (self[b] for b in range(len(self)))

    def to_torch(self, device: object = "cpu") -> SearchResult:
        """The same result with ``ids``, ``scores``, ``rows``, ``trajectories``, ``counts`` and
        numeric metadata as torch tensors on ``device`` (string columns stay numpy arrays)."""
        try:
            import torch
        except ImportError:
            from .errors import ConfigError

            raise ConfigError("to_torch needs the 'torch' extra: pip install trajmem[torch]") from None

        def t(a):
            return a if a is None or a.dtype.kind in "USO" else torch.as_tensor(a, device=device)

        return SearchResult(
            ids=t(self.ids),
            scores=t(self.scores),
            trajectories=t(self.trajectories),
            rows=t(self.rows),
            fingerprint=self.fingerprint,
            metadata={c: t(v) for c, v in self.metadata.items()},
            counts=t(self.counts),
        )


@dataclass(frozen=True, eq=False)
class PaddedResult:
    """Each query's top-``min(k, available)``, for callers that merge partial answers (the
    shards of a sharded memory; usearch's ``BatchMatches`` is the model).

    ``ids``/``scores``/``rows`` ``(B, W)`` and ``trajectories (B, W, T, 3)`` with
    ``W = max(counts)``; query ``b``'s real candidates are its first ``counts[b]`` columns, in
    (−score, id) order (the rest: id −1, score −inf, row −1, zero trajectory). ``metadata``:
    the memory's columns ``(B, W)`` for those candidates (padding: ``""`` or 0)."""

    ids: np.ndarray
    scores: np.ndarray
    rows: np.ndarray
    trajectories: np.ndarray
    counts: np.ndarray
    metadata: dict[str, np.ndarray] = field(default_factory=dict)


@runtime_checkable
class MemoryLike(Protocol):
    """What a planner, a benchmark or a CLI command needs of a memory, single or sharded (as
    FAISS's ``IndexShards`` is itself an ``Index``): its size, its encoder's fingerprint, the
    attached indexes, and ``search`` with one signature returning a :class:`SearchResult`
    (metadata columns included)."""

    @property
    def fingerprint(self) -> str: ...

    def __len__(self) -> int: ...

    @property
    def indexes(self) -> list[str]: ...

    def search(
        self,
        query: Any,
        k: int,
        *,
        exclude: Any = None,
        where: Any = None,
        fingerprint: str | None = None,
        unchecked: bool = False,
        index: str = "flat",
        params: Any = None,
    ) -> SearchResult: ...

    def add_index(self, spec: str, **kwargs: Any) -> Any: ...
