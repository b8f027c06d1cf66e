"""Exclusions: what each query of a batch must never return, compiled once for every backend.

``TrajectoryMemory.search(exclude=...)`` compiles its mapping into one :class:`RowFilter`
(:func:`compile_exclude`); every index (flat, reduced, FAISS, torch) applies that same filter
to its score blocks, so an exclusion means the same thing whichever index answers.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ExclusionWarning, InvalidKError, MetadataError, ShapeError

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
    #: ``(values (N,), lo (B,), hi (B,))``: query ``b`` may return only rows with lo ≤ value ≤ hi
    ranges: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...] = ()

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
        for vals, lo, hi in self.ranges:
            v = vals[None, start:stop]
            scores[(v < lo[q0 : q0 + b, None]) | (v > hi[q0 : q0 + b, None])] = -np.inf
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
        for vals, lo, hi in self.ranges:
            v = torch.as_tensor(vals[start:stop], device=scores.device)[None, :]
            lo_t = torch.as_tensor(lo[q0 : q0 + b], device=scores.device)[:, None]
            hi_t = torch.as_tensor(hi[q0 : q0 + b], device=scores.device)[:, None]
            scores[(v < lo_t) | (v > hi_t)] = -float("inf")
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
        ranges = tuple((vals, lo[queries], hi[queries]) for vals, lo, hi in self.ranges)
        return RowFilter(columns=cols, rows=rows, ranges=ranges)

    def excluded_mask(self, b: int, n: int) -> np.ndarray:
        """``(n,)`` bool: the rows query ``b`` excludes."""
        mask = np.zeros(n, dtype=bool)
        for codes, qcodes in self.columns:
            if qcodes[b] >= 0:
                mask |= codes == qcodes[b]
        if self.rows is not None and self.rows[b] is not None:
            mask[self.rows[b]] = True
        for vals, lo, hi in self.ranges:
            mask |= (vals < lo[b]) | (vals > hi[b])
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


def compile_where(
    where: Mapping[str, Any] | None, *, metadata: Mapping[str, np.ndarray], batch: int
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
    """The ranges of ``where``: a numeric metadata column name to ``(lo, hi)``, each bound one
    number or ``(B,)`` per query (inclusive; ``-inf``/``inf`` for none)."""
    if where is None:
        return ()
    if not isinstance(where, Mapping):
        raise MetadataError(f"where must be a mapping of column to (lo, hi), got {type(where).__name__}")
    out = []
    for name, bounds in where.items():
        if name not in metadata:
            raise MetadataError(
                f"cannot filter by {name!r}: the memory has no such metadata column "
                f"(columns: {sorted(metadata)})"
            )
        col = metadata[name]
        if col.dtype.kind not in "iuf":
            raise MetadataError(f"where[{name!r}] needs a numeric column, {name!r} is {col.dtype}")
        if not (isinstance(bounds, (tuple, list)) and len(bounds) == 2):
            raise MetadataError(f"where[{name!r}] must be (lo, hi), got {bounds!r:.80}")
        pair = []
        for which, v in zip(("lo", "hi"), bounds):
            try:
                arr = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                raise MetadataError(f"where[{name!r}] {which} must be numbers, got {v!r:.80}") from None
            if arr.ndim == 0:
                arr = np.full(batch, float(arr))
            if arr.shape != (batch,):
                raise ShapeError(
                    f"where[{name!r}] {which} must be one number or ({batch},), got shape {arr.shape}"
                )
            if np.isnan(arr).any():
                raise MetadataError(f"where[{name!r}] {which} holds NaN (use -inf/inf for no bound)")
            pair.append(arr)
        if (pair[0] > pair[1]).any():
            bad = int(np.argmax(pair[0] > pair[1]))
            raise MetadataError(f"where[{name!r}]: query {bad} has lo {pair[0][bad]} > hi {pair[1][bad]}")
        out.append((col.astype(np.float64), pair[0], pair[1]))
    return tuple(out)


def compile_exclude(
    exclude: Mapping[str, Any] | None,
    *,
    ids: np.ndarray,
    metadata: Mapping[str, np.ndarray],
    codes: Callable[[str], tuple[np.ndarray, np.ndarray]],
    batch: int,
    where: Mapping[str, Any] | None = None,
) -> RowFilter | None:
    """The :class:`RowFilter` of ``exclude`` for a batch of ``batch`` queries over rows with
    memory ``ids (N,)`` and ``metadata`` columns ``(N,)``; ``codes(column)`` gives a column's
    sorted unique values and ``(N,)`` int64 codes (cached by the caller). ``None``: nothing
    excluded. ``exclude`` maps ``"ids"`` to memory ids (one array for all queries, or one per
    query) and a column name to a value (one for all, or ``(B,)``)."""
    ranges = compile_where(where, metadata=metadata, batch=batch)
    if exclude is None or (isinstance(exclude, Mapping) and len(exclude) == 0):
        return RowFilter(ranges=ranges) if ranges else None
    if not isinstance(exclude, Mapping):
        raise MetadataError(f"exclude must be a mapping, got {type(exclude).__name__}")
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
    return RowFilter(columns=tuple(columns), rows=rows, ranges=ranges)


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


def _suffixes(value: str) -> list[str]:
    """``a/b/c`` -> ``["b/c", "c"]``: the value with each leading ``/``-separated part dropped."""
    parts = value.split("/")
    return ["/".join(parts[i:]) for i in range(1, len(parts))]


def check_exclusion_values(exclude: Mapping[str, Any] | None, unique: Callable[[str], np.ndarray]) -> None:
    """Refuse or flag an exclusion that silently excludes nothing.

    For each metadata column of ``exclude`` (``unique(column)`` gives the column's sorted unique
    values): when none of the given values occurs in the column, a value that equals a column
    value up to a ``source/`` prefix (``scene-0061`` against ``nuscenes/scene-0061``, or the
    other way round) is a :class:`MetadataError` — two spellings of one log identity —, and
    otherwise an :class:`ExclusionWarning` names the column and samples of both sides (queries
    from logs the memory does not hold: nothing to exclude, which may be meant)."""
    if not exclude or not isinstance(exclude, Mapping):
        return
    for name, value in exclude.items():
        if name in ID_EXCLUDE_KEYS:
            continue
        uniq = unique(name)
        vals = np.unique(np.asarray(value).reshape(-1))
        if len(uniq) == 0 or len(vals) == 0:
            continue
        if uniq.dtype.kind in "US" and vals.dtype.kind in "US":
            vals = vals.astype(str)
            known = np.asarray(uniq).astype(str)
        else:
            known = np.asarray(uniq)
        if np.isin(vals, known).any():
            continue
        if known.dtype.kind == "U":
            present = set(known.tolist())
            by_suffix: dict[str, str] = {}
            for u in known.tolist():
                for suf in _suffixes(u):
                    by_suffix.setdefault(suf, u)
            for v in vals.tolist()[:10_000]:
                near = by_suffix.get(v) or next((s for s in _suffixes(v) if s in present), None)
                if near is not None:
                    raise MetadataError(
                        f"exclude[{name!r}] matches no row: its value {v!r} is spelled {near!r} in the "
                        f"memory's {name!r} column. Use one identity for both (Windows.log is what "
                        f"Windows.metadata() writes); nothing was searched"
                    )
        sample_q = ", ".join(repr(x) for x in vals.tolist()[:3])
        sample_c = ", ".join(repr(x) for x in known.tolist()[:3])
        warnings.warn(
            f"exclude[{name!r}] excludes nothing: none of its {len(vals)} value(s) ({sample_q}"
            f"{', …' if len(vals) > 3 else ''}) occurs in the memory's {name!r} column ({len(known)} "
            f"values such as {sample_c})",
            ExclusionWarning,
            stacklevel=3,
        )
