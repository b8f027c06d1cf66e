"""FAISS indexes by factory string (``faiss:HNSW32``, ``faiss:IVF1024,Flat``, ``faiss:SQ8``,
``faiss:PCA128,Flat`` …), inner product on the unit keys, the ``faiss`` extra.

FAISS finds a shortlist of ``ceil(alpha·K)`` rows; the memory re-scores it canonically, so ids
are memory ids and scores are exact for every row returned. Per-call parameters (``nprobe``,
``efSearch``) go through FAISS's ``SearchParameters`` objects and never change shared state;
a ``-1`` placeholder never reaches the user: too few rows is an error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError, InvalidKError
from .base import Capabilities, HNSWParams, IVFParams, SearchParams, Shortlists
from .filters import RowFilter


def _faiss():
    try:
        import faiss
    except ImportError:
        raise ConfigError("FAISS indexes need the 'faiss' extra: pip install trajmem[faiss]") from None
    return faiss


#: Rows handed to FAISS's ``add`` at a time (a memory-mapped key matrix is never copied whole).
ADD_ROWS = 1 << 16


def default_alpha(factory: str) -> float:
    """The default shortlist factor of a FAISS ``factory``: 1 for inverted lists of full
    vectors (``IVF…,Flat``): they score the probed lists exactly in float32, so a longer
    shortlist from the same lists adds no recall (measured: recall@300 equal at α 1 and 2 for
    nprobe 8–64), only re-score work; 2 elsewhere (HNSW's search widens with it, quantized
    codes and transformed vectors are re-ranked, ``Flat`` keeps a margin for float32 rounding
    at the K-th)."""
    parts = [p.strip() for p in factory.split(",")]
    # only the plain form: a transform in front (PCA, OPQ…) scores the lists in another space
    return 1.0 if len(parts) == 2 and parts[0].startswith("IVF") and parts[1] == "Flat" else 2.0


@dataclass(repr=False)
class FaissIndex:
    factory: str
    index: Any
    alpha: float = 2.0
    #: FAISS SearchParameters by (m, nprobe, efSearch), built once (without a selector only:
    #: a selector's bitmap differs per call)
    _params_cache: dict = field(default_factory=dict, compare=False)

    @property
    def name(self) -> str:
        return f"faiss:{self.factory}"

    def __repr__(self) -> str:
        return (
            f"FaissIndex({self.name!r}: {int(self.index.ntotal):,} keys of {int(self.index.d):,} dims, "
            f"inner product, alpha {self.alpha:g})"
        )

    @classmethod
    def build(
        cls,
        keys: np.ndarray,
        factory: str,
        *,
        alpha: float | None = None,
        seed: int = 42,
        train_rows: int = 100_000,
    ) -> FaissIndex:
        """Train (on up to ``train_rows`` seeded rows) and fill a FAISS ``factory`` index.
        ``alpha`` (the shortlist is ``ceil(alpha·K)`` rows; default :func:`default_alpha`)."""
        faiss = _faiss()
        alpha = default_alpha(factory) if alpha is None else alpha
        try:
            index = faiss.index_factory(keys.shape[1], factory, faiss.METRIC_INNER_PRODUCT)
        except Exception as exc:
            raise ConfigError(f"FAISS cannot build {factory!r}: {exc}") from None
        if not index.is_trained:
            rng = np.random.default_rng(seed)
            rows = np.sort(rng.choice(len(keys), size=min(train_rows, len(keys)), replace=False))
            index.train(np.ascontiguousarray(keys[rows], dtype=np.float32))
        for s in range(0, len(keys), ADD_ROWS):  # in chunks: the keys may be a memory map
            index.add(np.ascontiguousarray(keys[s : s + ADD_ROWS], dtype=np.float32))
        return cls(factory=factory, index=index, alpha=float(alpha))

    @property
    def capabilities(self) -> Capabilities:
        """Never certified exact: even ``Flat`` returns a fixed ``ceil(α·K)`` rows by float32
        score, with no slack for rows that float32 rounding moves across the K-th (the flat
        index keeps those); quantizing factories (PQ, SQ, LSH) scan in reduced precision."""
        quantized = any(t in self.factory for t in ("PQ", "SQ", "LSH", "RaBitQ"))
        return Capabilities(exact=False, persists=True, precision="quantized" if quantized else "float32")

    @property
    def params_type(self) -> type[SearchParams]:
        """What a search of this index takes: :class:`IVFParams` for IVF factories,
        :class:`HNSWParams` for HNSW ones, :class:`SearchParams` (``alpha``) otherwise."""
        if "IVF" in self.factory:
            return IVFParams
        if "HNSW" in self.factory:
            return HNSWParams
        return SearchParams

    def _native_params(self, m: int, params: SearchParams | None, sel: Any = None) -> Any:
        """FAISS ``SearchParameters`` for this index's structure (pre-transforms and refinement
        wrap the parameters of the index inside them), with ``nprobe``/``efSearch`` from
        ``params`` and the id selector ``sel``; ``None`` when there is nothing to set."""
        faiss = _faiss()
        nprobe = params.nprobe if isinstance(params, IVFParams) else None
        ef_search = params.ef_search if isinstance(params, HNSWParams) else None
        if nprobe is None and ef_search is None and sel is None and "HNSW" not in self.factory:
            return None
        key = (m, nprobe, ef_search)
        # without nprobe the parameters read the index's own nprobe, which its owner may change
        cacheable = sel is None and (nprobe is not None or "IVF" not in self.factory)
        if cacheable and key in self._params_cache:
            return self._params_cache[key]

        def build(index: Any) -> Any:
            index = faiss.downcast_index(index)
            if isinstance(index, faiss.IndexPreTransform):
                return faiss.SearchParametersPreTransform(index_params=build(index.index))
            if isinstance(index, faiss.IndexRefine):
                return faiss.IndexRefineSearchParameters(base_index_params=build(index.base_index))
            if isinstance(index, faiss.IndexIVF):
                out = faiss.SearchParametersIVF(sel=sel) if sel is not None else faiss.SearchParametersIVF()
                out.nprobe = int(nprobe) if nprobe is not None else int(index.nprobe)
                return out
            if isinstance(index, faiss.IndexHNSW):
                out = faiss.SearchParametersHNSW(sel=sel) if sel is not None else faiss.SearchParametersHNSW()
                # HNSW returns at most efSearch rows
                out.efSearch = int(ef_search) if ef_search is not None else max(m, 64)
                return out
            return faiss.SearchParameters(sel=sel) if sel is not None else faiss.SearchParameters()

        out = build(self.index)
        if cacheable:
            self._params_cache[key] = out
        return out

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        """Each query's shortlist of ``ceil(alpha·k)`` rows. Exclusions (``row_filter``) run
        inside FAISS through an ``IDSelectorBitmap`` of the rows a query may return, one FAISS
        search per group of queries with the same excluded rows (typically: per log)."""
        faiss = _faiss()
        alpha = None if params is None else params.alpha
        m = int(min(self.index.ntotal, np.ceil((self.alpha if alpha is None else alpha) * k)))
        q = np.ascontiguousarray(queries32)
        if row_filter is None:
            _, rows = self.index.search(q, m, params=self._native_params(m, params))
        else:
            n = int(self.index.ntotal)
            groups: dict[bytes, tuple[np.ndarray, list[int]]] = {}  # allowed rows -> queries
            for b in range(len(q)):
                bitmap = np.packbits(~row_filter.excluded_mask(b, n), bitorder="little")
                groups.setdefault(bitmap.tobytes(), (bitmap, []))[1].append(b)
            rows = np.full((len(q), m), -1, np.int64)
            for bitmap, members in groups.values():
                sel = faiss.IDSelectorBitmap(bitmap)  # keeps a reference to the bitmap
                _, rows[members] = self.index.search(
                    q[members], m, params=self._native_params(m, params, sel)
                )
        found = rows >= 0
        if found.all():  # every query has its m rows: one matrix for the whole batch
            if m < k:
                raise InvalidKError(f"{self.name} holds only {m} rows, fewer than k={k}")
            return Shortlists.from_matrix(rows, np.arange(m) < k)  # FAISS's own K best come first
        out = Shortlists()
        out.likely = []
        for i, r in enumerate(rows):
            r = r[found[i]]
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
