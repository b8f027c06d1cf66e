"""Indexes behind a memory. ``flat`` (exact) is the default."""

from .base import Index, RowFilter, Shortlists
from .canonical import canonical_topk, rescore
from .rounding import shortlist_slack
from .flat import FlatIndex, flat_shortlists, knn

__all__ = [
    "Index",
    "RowFilter",
    "Shortlists",
    "FlatIndex",
    "flat_shortlists",
    "knn",
    "canonical_topk",
    "rescore",
    "shortlist_slack",
]
