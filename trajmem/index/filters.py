"""Exclusions: what each query of a batch must never return, compiled once for every backend.

``TrajectoryMemory.search(exclude=...)`` compiles its mapping into one :class:`RowFilter`
(:func:`compile_exclude`); every index (flat, reduced, FAISS, torch) applies that same filter
to its score blocks, so an exclusion means the same thing whichever index answers.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InvalidKError, MetadataError, ShapeError

#: The keys of ``exclude`` that name memory ids rather than a metadata column.
ID_EXCLUDE_KEYS = ("id", "ids")


@dataclass(frozen=True)
class RowFilter:
    """Rows that each query of a batch must never return.

    ``columns`` holds ``(codes, query_codes)`` pairs: ``codes (N,)`` integer codes of one
    metadata column and ``query_codes (B,)`` the code each query excludes (−1: none).
    ``rows`` holds, per query, the sorted row numbers excluded by id (or ``None``).
    """

    columns: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    rows: tuple[np.ndarray | None, ...] | None = None

    def apply(self, scores: Any, start: int, queries: int = 0) -> None:
        """Set excluded entries of a ``(b, C)`` score block to −inf, in place. The block covers
        rows ``start..start+C`` and queries ``queries..queries+b`` of the batch; it is a numpy
        array or a torch tensor (on any device)."""
        if isinstance(scores, np.ndarray):
            self._apply_numpy(scores, start, queries)
        else:
            self._apply_torch(scores, start, queries)

    def _apply_numpy(self, scores: np.ndarray, start: int, q0: int) -> None:
        b, stop = scores.shape[0], start + scores.shape[1]
        for codes, qcodes in self.columns:
            mask = codes[None, start:stop] == qcodes[q0 : q0 + b, None]
            scores[mask] = -np.inf
        if self.rows is not None:
            for i in range(b):
                rows = self.rows[q0 + i]
                if rows is None or len(rows) == 0:
                    continue
                lo, hi = np.searchsorted(rows, [start, stop])
                scores[i, rows[lo:hi] - start] = -np.inf

    def _apply_torch(self, scores: Any, start: int, q0: int) -> None:
        import torch

        b, stop = scores.shape[0], start + scores.shape[1]
        for codes, qcodes in self.columns:
            c = torch.as_tensor(codes[start:stop], device=scores.device)
            qc = torch.as_tensor(qcodes[q0 : q0 + b], device=scores.device)
            scores[c[None, :] == qc[:, None]] = -float("inf")
        if self.rows is not None:
            for i in range(b):
                rows = self.rows[q0 + i]
                if rows is None or len(rows) == 0:
                    continue
                lo, hi = np.searchsorted(rows, [start, stop])
                scores[i, torch.as_tensor(rows[lo:hi] - start, device=scores.device)] = -float("inf")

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

    def check_k(self, k: object, n: int, batch: int) -> int:
        """``k`` as an int every query of the batch can reach over ``n`` rows after the
        exclusions (:class:`InvalidKError` naming the worst query otherwise)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise InvalidKError(f"k must be an integer, got {k!r}")
        avail = self.available(n, batch)
        worst = int(avail.argmin())
        if k < 1 or k > avail[worst]:
            raise InvalidKError(
                f"k={k} is outside 1..{int(avail[worst])}: after exclusions query {worst} "
                f"can return only {int(avail[worst])} of the memory's {n} rows"
            )
        return int(k)


def compile_exclude(
    exclude: Mapping[str, Any] | None,
    *,
    ids: np.ndarray,
    metadata: Mapping[str, np.ndarray],
    codes: Callable[[str], tuple[np.ndarray, np.ndarray]],
    batch: int,
) -> RowFilter | None:
    """The :class:`RowFilter` of ``exclude`` for a batch of ``batch`` queries over rows with
    memory ``ids (N,)`` and ``metadata`` columns ``(N,)``; ``codes(column)`` gives a column's
    sorted unique values and ``(N,)`` int64 codes (cached by the caller). ``None``: nothing
    excluded. ``exclude`` maps ``"ids"`` to memory ids (one array for all queries, or one per
    query) and a column name to a value (one for all, or ``(B,)``)."""
    if exclude is None:
        return None
    if not isinstance(exclude, Mapping):
        raise MetadataError(f"exclude must be a mapping, got {type(exclude).__name__}")
    if len(exclude) == 0:
        return None
    columns: list[tuple[np.ndarray, np.ndarray]] = []
    rows: tuple[np.ndarray | None, ...] | None = None
    for name, value in exclude.items():
        if name in ID_EXCLUDE_KEYS:
            rows = _excluded_rows(ids, value, batch)
            continue
        if name not in metadata:
            raise MetadataError(
                f"cannot exclude by {name!r}: the memory has no such metadata column "
                f"(columns: {sorted(metadata)}; use 'ids' for memory ids)"
            )
        col = metadata[name]
        vals = np.asarray(value)
        if vals.ndim == 0:
            vals = np.repeat(vals[None], batch)
        if vals.shape != (batch,):
            raise ShapeError(
                f"exclude[{name!r}] must be one value or one per query ({batch},), got shape {vals.shape}"
            )
        if vals.dtype == object or vals.dtype.kind not in "biufUS":
            raise MetadataError(
                f"exclude[{name!r}] must hold numbers, booleans or strings like the column, got {value!r:.80}"
            )
        if (col.dtype.kind == "U") != (vals.dtype.kind in "US"):
            raise MetadataError(
                f"exclude[{name!r}] values of dtype {vals.dtype} cannot match column dtype {col.dtype}"
            )
        uniq, col_codes = codes(name)
        vals = vals.astype(uniq.dtype) if vals.dtype.kind in "US" else vals
        pos = np.clip(np.searchsorted(uniq, vals), 0, len(uniq) - 1)
        qcodes = np.where(uniq[pos] == vals, pos, -1).astype(np.int64)
        columns.append((col_codes, qcodes))
    return RowFilter(columns=tuple(columns), rows=rows)


def _excluded_rows(ids: np.ndarray, value: object, batch: int) -> tuple[np.ndarray | None, ...]:
    """Per query, the sorted row numbers of the memory ids in ``value``."""
    per_query = (
        isinstance(value, Sequence)
        and not isinstance(value, str)
        and len(value) == batch
        and all(np.ndim(v) == 1 for v in value)
    )
    lists: list[Any] = list(value) if per_query else [value] * batch  # type: ignore[call-overload]
    order = np.argsort(ids)
    sorted_ids = ids[order]
    out: list[np.ndarray | None] = []
    for v in lists:
        arr = np.asarray(v)
        if arr.ndim == 0:
            arr = arr[None]
        if arr.ndim != 1 or (len(arr) and arr.dtype.kind not in "iu"):
            raise MetadataError(
                f"exclude['ids'] must be integer memory ids (one array, or one per query), got {arr!r:.80}"
            )
        pos = np.clip(np.searchsorted(sorted_ids, arr), 0, len(sorted_ids) - 1)
        hit = sorted_ids[pos] == arr if len(arr) else np.zeros(0, bool)
        out.append(np.unique(order[pos[hit]]))
    return tuple(out)
