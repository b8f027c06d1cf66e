"""Re-rank interfaces and the gated selection of one candidate per scene.

A :class:`Reranker` scores every candidate of a scene; a :class:`Gate` gives each candidate a
probability of failing (leaving the drivable area, an infeasible manoeuvre). :func:`select`
keeps the candidates whose failure probability is at most ``tau``, takes the argmax of the
scores among them, and falls back to the ungated ranking for a scene whose every candidate
was rejected, recording which scenes fell back.
"""

from __future__ import annotations

from collections.abc import Mapping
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


def fuse_scores(
    metric_probabilities: Mapping[str, object],
    weights: Mapping[str, float],
    retrieval_scores: object,
    *,
    prior_weight: float = 0.0,
    temperature: float = 0.05,
    eps: float = 1e-6,
) -> np.ndarray:
    """GTRS-style fused scores ``(B, K)``: ``Σ_m w_m · log p̂_m + λ · log softmax(cos / T)``.

    ``metric_probabilities`` maps metric names (``"nc"``, ``"dac"``, ``"ep"``, …) to predicted
    probabilities ``(B, K)`` in [0, 1] (clipped to ``[eps, 1]`` before the log); ``weights`` their
    ``w_m`` (every weighted metric must be given); ``retrieval_scores (B, K)`` the cosines of the
    search; ``prior_weight`` is λ (0: the scorer alone), ``temperature`` T > 0. Choose ``w``, λ and
    T on validation scenes, never on the reported ones."""
    cos = as_float_array(retrieval_scores, "retrieval_scores", np.float64)
    if cos.ndim != 2:
        raise ShapeError(f"retrieval_scores must be (B, K), got {cos.shape}")
    check_finite(cos, "retrieval_scores")
    for name, v in (("prior_weight", prior_weight), ("temperature", temperature), ("eps", eps)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ConfigError(f"{name} must be a finite number, got {v!r}")
    if temperature <= 0 or not 0 < eps < 1 or prior_weight < 0:
        raise ConfigError(
            "need temperature > 0, 0 < eps < 1 and prior_weight >= 0; "
            f"got {temperature!r}, {eps!r}, {prior_weight!r}"
        )
    missing = [m for m in weights if m not in metric_probabilities]
    if missing:
        raise ConfigError(
            f"weighted metrics {missing} have no probabilities (have {sorted(metric_probabilities)})"
        )
    out = np.zeros(cos.shape)
    for m, w in weights.items():
        p = _per_candidate(metric_probabilities[m], cos.shape, f"metric_probabilities[{m!r}]")
        if (p < 0).any() or (p > 1).any():
            raise ConfigError(f"metric_probabilities[{m!r}] must lie in [0, 1]")
        out += float(w) * np.log(np.clip(p, eps, 1.0))
    if prior_weight:
        z = cos / temperature
        z = z - z.max(axis=1, keepdims=True)
        out += prior_weight * (z - np.log(np.exp(z).sum(axis=1, keepdims=True)))
    return out


def _per_candidate(values: object, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = as_float_array(values, name, np.float64)
    if arr.shape != shape:
        raise ShapeError(f"{name} must have the shape of the candidates {shape}, got {arr.shape}")
    check_finite(arr, name)
    return arr


#: what :func:`select` does for a scene whose every candidate the gate rejects
FALLBACKS = ("ungated", "least_risk")


def select(
    result: SearchResult,
    *,
    scores: object | None = None,
    failure_probability: object | None = None,
    tau: float = 0.2,
    fallback: str = "ungated",
) -> Selection:
    """Masked argmax with fallback (docs/conventions.md). Without ``scores`` the retrieval ranking is the
    score; without ``failure_probability`` nothing is gated. Ties go to the better-ranked
    candidate. For a scene whose every candidate is rejected, ``fallback="ungated"`` (the
    paper's) takes the argmax of the scores over all of them, ``"least_risk"`` the candidate with
    the lowest failure probability (ties: the higher score, then the better rank)."""
    if not isinstance(result, SearchResult):
        raise ConfigError(f"select needs a SearchResult, got {type(result).__name__}")
    if fallback not in FALLBACKS:
        raise ConfigError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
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
    if fallback == "least_risk" and fell_back.any():
        rows = np.flatnonzero(fell_back)
        least = p[rows] == p[rows].min(axis=1, keepdims=True)
        index[rows] = np.where(least, s[rows], -np.inf).argmax(1)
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
