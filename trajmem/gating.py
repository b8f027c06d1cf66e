"""Re-rank interfaces and the gated selection of one candidate per scene.

A :class:`Reranker` scores every candidate of a scene; a :class:`Gate` gives each candidate a
probability of failing (leaving the drivable area, an infeasible manoeuvre). :func:`select`
keeps the candidates whose failure probability is at most ``tau``, takes the argmax of the
scores among them, and falls back to the ungated ranking for a scene whose every candidate
was rejected, recording which scenes fell back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._validate import as_float_array, check_finite
from .errors import ConfigError, ShapeError
from .result import SearchResult


@runtime_checkable
class Reranker(Protocol):
    """Scores ``(B, K)`` (higher is better) for the candidates of a search result."""

    def score(self, candidates: SearchResult, context: Any) -> np.ndarray: ...


@runtime_checkable
class Gate(Protocol):
    """Failure probabilities ``(B, K)`` in [0, 1] for the candidates of a search result."""

    def failure_probability(self, candidates: SearchResult, context: Any) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class Selection:
    """One chosen candidate per scene. ``index (B,)``: its position in the top-K; ``ids``,
    ``trajectories (B, T, 3)``, ``score`` (the re-ranker's, or the retrieval score without one),
    ``failure_probability`` (NaN without a gate), ``kept (B,)``: candidates that passed the
    gate, ``fell_back (B,)``: scenes whose every candidate was rejected."""

    index: np.ndarray
    ids: np.ndarray
    trajectories: np.ndarray
    score: np.ndarray
    failure_probability: np.ndarray
    kept: np.ndarray
    fell_back: np.ndarray

    def __len__(self) -> int:
        return len(self.index)


def _per_candidate(values: object, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = as_float_array(values, name, np.float64)
    if arr.shape != shape:
        raise ShapeError(f"{name} must have the shape of the candidates {shape}, got {arr.shape}")
    check_finite(arr, name)
    return arr


def select(
    result: SearchResult,
    *,
    scores: object | None = None,
    failure_probability: object | None = None,
    tau: float = 0.2,
) -> Selection:
    """Masked argmax with fallback (docs/conventions.md). Without ``scores`` the retrieval ranking is the
    score; without ``failure_probability`` nothing is gated. Ties go to the better-ranked
    candidate."""
    if not isinstance(result, SearchResult):
        raise ConfigError(f"select needs a SearchResult, got {type(result).__name__}")
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0.0 <= float(tau) <= 1.0:
        raise ConfigError(f"tau must be a probability in [0, 1], got {tau!r}")
    shape = result.ids.shape
    s = result.scores.astype(np.float64) if scores is None else _per_candidate(scores, shape, "scores")
    if failure_probability is None:
        p = np.full(shape, np.nan)
        keep = np.ones(shape, dtype=bool)
    else:
        p = _per_candidate(failure_probability, shape, "failure_probability")
        if (p < 0).any() or (p > 1).any():
            bad = p[(p < 0) | (p > 1)][0]
            raise ConfigError(f"failure_probability must lie in [0, 1], got {bad!r}")
        keep = p <= tau
    kept = keep.sum(1)
    fell_back = kept == 0
    masked = np.where(keep | fell_back[:, None], s, -np.inf)
    index = masked.argmax(1)  # first maximum: the better-ranked candidate wins a tie
    b = np.arange(len(index))
    return Selection(
        index=index.astype(np.int64),
        ids=result.ids[b, index],
        trajectories=result.trajectories[b, index],
        score=s[b, index],
        failure_probability=p[b, index],
        kept=kept.astype(np.int64),
        fell_back=fell_back,
    )
