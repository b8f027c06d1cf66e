"""FAISS indexes by factory string (``faiss:HNSW32``, ``faiss:IVF1024,Flat``, ``faiss:SQ8``,
``faiss:PCA128,Flat`` …), inner product on the unit keys, the ``faiss`` extra.

FAISS finds a shortlist of ``ceil(alpha·K)`` rows; the memory re-scores it canonically, so ids
are memory ids and scores are exact for every row returned. Per-call parameters (``nprobe``,
``efSearch``) go through FAISS's ``SearchParameters`` objects and never change shared state;
a ``-1`` placeholder never reaches the user: too few rows is an error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError, InvalidKError
from .base import HNSWParams, IVFParams, SearchParams, Shortlists
from .filters import RowFilter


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

    @property
    def params_type(self) -> type[SearchParams]:
        """What a search of this index takes: :class:`IVFParams` for IVF factories,
        :class:`HNSWParams` for HNSW ones, :class:`SearchParams` (``alpha``) otherwise."""
        if "IVF" in self.factory:
            return IVFParams
        if "HNSW" in self.factory:
            return HNSWParams
        return SearchParams

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        if row_filter is not None:
            raise ConfigError(
                "exclusions are not supported by FAISS indexes here; use the flat or reduced index"
            )
        faiss = _faiss()
        alpha = None if params is None else params.alpha
        m = int(min(self.index.ntotal, np.ceil((self.alpha if alpha is None else alpha) * k)))
        native = None
        if isinstance(params, IVFParams) and params.nprobe is not None:
            native = faiss.SearchParametersIVF(nprobe=int(params.nprobe))
        ef_search = params.ef_search if isinstance(params, HNSWParams) else None
        if ef_search is None and "HNSW" in self.factory and not isinstance(params, IVFParams):
            ef_search = max(m, 64)  # HNSW returns at most efSearch rows
        if ef_search is not None:
            native = faiss.SearchParametersHNSW(efSearch=int(ef_search))
        _, rows = self.index.search(np.ascontiguousarray(queries32), m, params=native)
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
