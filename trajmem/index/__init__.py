"""Indexes behind a memory: ``flat`` (exact, the default), ``reduced``, ``faiss:<factory>`` and
the torch indexes (:mod:`trajmem.index.registry` lists the specs). Every index keeps the
:class:`Index` protocol: it proposes shortlists and the memory re-scores them canonically."""

from .base import (
    Capabilities,
    FlatParams,
    HNSWParams,
    Index,
    IVFParams,
    SearchParams,
    Shortlists,
    capabilities,
)
from .bench import IndexReport, bench_indexes, recall_at_k
from .canonical import canonical_topk, rescore
from .filters import RowFilter
from .flat import FlatIndex, KnnResult, flat_shortlists, knn
from .registry import SPECS
from .rounding import shortlist_slack

__all__ = [
    "Capabilities",
    "capabilities",
    "Index",
    "SearchParams",
    "IVFParams",
    "FlatParams",
    "HNSWParams",
    "RowFilter",
    "Shortlists",
    "SPECS",
    "FlatIndex",
    "KnnResult",
    "flat_shortlists",
    "knn",
    "canonical_topk",
    "rescore",
    "shortlist_slack",
    "recall_at_k",
    "bench_indexes",
    "IndexReport",
]
