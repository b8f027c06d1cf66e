"""What every index shares: the index protocol and per-query row filters."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class RowFilter:
    """Rows that each query of a batch must never return.

    ``columns`` holds ``(codes, query_codes)`` pairs: ``codes (N,)`` integer codes of one
    metadata column and ``query_codes (B,)`` the code each query excludes (−1: none).
    ``rows`` holds, per query, the sorted row numbers excluded by id (or ``None``).
    """

    columns: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    rows: tuple[np.ndarray | None, ...] | None = None

    def apply(self, scores: np.ndarray, start: int) -> None:
        """Set excluded entries of a ``(B, C)`` score block covering rows ``start..`` to −inf."""
        stop = start + scores.shape[1]
        for codes, qcodes in self.columns:
            mask = codes[None, start:stop] == qcodes[:, None]
            scores[mask] = -np.inf
        if self.rows is not None:
            for b, rows in enumerate(self.rows):
                if rows is None or len(rows) == 0:
                    continue
                lo, hi = np.searchsorted(rows, [start, stop])
                scores[b, rows[lo:hi] - start] = -np.inf

    def subset(self, queries: np.ndarray) -> RowFilter:
        """The filter of the queries ``queries`` (indices into this batch), in that order."""
        cols = tuple((codes, qcodes[queries]) for codes, qcodes in self.columns)
        rows = None if self.rows is None else tuple(self.rows[int(i)] for i in queries)
        return RowFilter(columns=cols, rows=rows)

    def excluded_mask(self, b: int, n: int) -> np.ndarray:
        """``(n,)`` bool: the rows query ``b`` excludes."""
        mask = np.zeros(n, dtype=bool)
        for codes, qcodes in self.columns:
            if qcodes[b] >= 0:
                mask |= codes == qcodes[b]
        if self.rows is not None and self.rows[b] is not None:
            mask[self.rows[b]] = True
        return mask

    def available(self, n: int, batch: int) -> np.ndarray:
        """``(B,)`` number of rows each query may still return."""
        return np.array([n - int(self.excluded_mask(b, n).sum()) for b in range(batch)])


class Shortlists(list):
    """Per-query candidate rows (a list of int64 arrays), as :meth:`Index.shortlists` returns
    them, optionally with ``likely``: per query a bool array marking the rows the index expects
    in the top-K. The canonical re-score scores those in float64 at once instead of passing
    them through its float32 prefilter first; a wrong hint costs time, never a result."""

    likely: list[np.ndarray] | None = None


class Index(Protocol):
    """A structure that finds, for each query, a shortlist containing its exact top-K."""

    def shortlists(
        self, queries32: np.ndarray, k: int, *, row_filter: RowFilter | None = None
    ) -> Sequence[np.ndarray]: ...
