"""FAISS indexes by factory string (``faiss:HNSW32``, ``faiss:IVF1024,Flat``, ``faiss:SQ8``,
``faiss:PCA128,Flat`` …), inner product on the unit keys, the ``faiss`` extra.

FAISS finds a shortlist of ``ceil(alpha·K)`` rows; the memory re-scores it canonically, so ids
are memory ids and scores are exact for every row returned. Per-call parameters (``nprobe``,
``efSearch``) go through FAISS's ``SearchParameters`` objects and never change shared state;
a ``-1`` placeholder never reaches the user: too few rows is an error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError, InvalidKError
from .base import RowFilter, Shortlists


def _faiss():
    try:
        import faiss
    except ImportError:
        raise ConfigError("FAISS indexes need the 'faiss' extra: pip install trajmem[faiss]") from None
    return faiss


@dataclass
class FaissIndex:
    factory: str
    index: Any
    alpha: float = 2.0

    @property
    def name(self) -> str:
        return f"faiss:{self.factory}"

    @classmethod
    def build(
        cls, keys: np.ndarray, factory: str, *, alpha: float = 2.0, seed: int = 42, train_rows: int = 100_000
    ) -> FaissIndex:
        faiss = _faiss()
        try:
            index = faiss.index_factory(keys.shape[1], factory, faiss.METRIC_INNER_PRODUCT)
        except Exception as exc:
            raise ConfigError(f"FAISS cannot build {factory!r}: {exc}") from None
        x = np.ascontiguousarray(keys, dtype=np.float32)
        if not index.is_trained:
            rng = np.random.default_rng(seed)
            rows = np.sort(rng.choice(len(x), size=min(train_rows, len(x)), replace=False))
            index.train(x[rows])
        index.add(x)
        return cls(factory=factory, index=index, alpha=float(alpha))

    def _params(self, nprobe: int | None, ef_search: int | None):
        faiss = _faiss()
        for name, v in (("nprobe", nprobe), ("ef_search", ef_search)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        if nprobe is not None:
            return faiss.SearchParametersIVF(nprobe=int(nprobe))
        if ef_search is not None:
            return faiss.SearchParametersHNSW(efSearch=int(ef_search))
        return None

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        alpha: float | None = None,
        nprobe: int | None = None,
        ef_search: int | None = None,
    ) -> Sequence[np.ndarray]:
        if row_filter is not None:
            raise ConfigError(
                "exclusions are not supported by FAISS indexes here; use the flat or reduced index"
            )
        m = int(min(self.index.ntotal, np.ceil((self.alpha if alpha is None else alpha) * k)))
        if ef_search is None and nprobe is None and "HNSW" in self.factory:
            ef_search = max(m, 64)  # HNSW returns at most efSearch rows
        params = self._params(nprobe, ef_search)
        _, rows = self.index.search(np.ascontiguousarray(queries32), m, params=params)
        out = Shortlists()
        out.likely = []
        for i, r in enumerate(rows):
            r = r[r >= 0]
            if len(r) < k:
                raise InvalidKError(
                    f"{self.name} found only {len(r)} rows for query {i}, fewer than k={k}: raise "
                    "nprobe/efSearch or lower k"
                )
            out.append(r.astype(np.int64))
            out.likely.append(np.arange(len(r)) < k)  # FAISS's own K best come first
        return out

    @property
    def nbytes(self) -> int:
        faiss = _faiss()
        return int(faiss.serialize_index(self.index).nbytes)
