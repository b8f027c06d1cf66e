"""The retrieval planner: query → search (excluding the scene's own log) → score → gate → select.

``RetrievalPlanner(producer, memory, k=300, scorer=None, gate=None, tau=0.2,
fallback="ungated")``; ``plan(batch, context)`` returns the chosen trajectory of every scene with
its diagnostics. Without a scorer the retrieval ranking decides; without a gate nothing is
masked; where the gate rejects every candidate, ``fallback`` decides as in ``trajmem.select``
(``"ungated"``: the paper's, the scores over all; ``"least_risk"``: the lowest failure
probability) (docs/conventions.md's ``select``), or ``"brake"`` (beyond the paper; a gate that is
a :class:`~trajmem_models.safety.SafetyFilter`): the least-risk candidate's path, re-timed to
brake until no forecast agent is touched (:meth:`~trajmem_models.safety.SafetyFilter.brake`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

import trajmem
from trajmem.errors import ConfigError, ExclusionWarning
from trajmem.gating import FALLBACKS


@dataclass(frozen=True, eq=False)
class Plan:
    """``trajectory (B, 8, 3)`` chosen; ``id``, ``rank`` (0 = the retrieval's best), ``score``
    and ``failure_probability`` of the chosen candidate ``(B,)``; ``fell_back (B,)``: every
    candidate was gated out and the fallback decided; ``candidates`` the search result,
    ``scores`` and ``failure_probabilities`` ``(B, K)`` of all candidates; ``braked (B,)``: the
    trajectory is the chosen candidate's path re-timed to brake (``fallback="brake"``)."""

    trajectory: np.ndarray
    id: np.ndarray
    rank: np.ndarray
    score: np.ndarray
    failure_probability: np.ndarray
    fell_back: np.ndarray
    candidates: trajmem.SearchResult
    scores: np.ndarray
    failure_probabilities: np.ndarray
    braked: np.ndarray | None = None


class RetrievalPlanner:
    def __init__(
        self,
        producer: Any,
        memory: trajmem.TrajectoryMemory,
        *,
        k: int = 300,
        scorer: Any = None,
        gate: Any = None,
        tau: float = 0.2,
        exclude_column: str | None = "log",
        fallback: str = "ungated",
    ) -> None:
        if not isinstance(producer, trajmem.QueryProducer):
            raise ConfigError(
                f"producer must implement produce(batch) -> Query, got {type(producer).__name__}"
            )
        if scorer is not None and not isinstance(scorer, trajmem.Reranker):
            raise ConfigError(
                f"scorer must implement score(candidates, context), got {type(scorer).__name__}"
            )
        if gate is not None and not isinstance(gate, trajmem.Gate):
            raise ConfigError(
                f"gate must implement failure_probability(candidates, context), got {type(gate).__name__}"
            )
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= len(memory):
            raise ConfigError(f"k must be in 1..{len(memory)}, got {k!r}")
        if not (isinstance(tau, (int, float)) and 0.0 <= tau <= 1.0):
            raise ConfigError(f"tau must be a probability in [0, 1], got {tau!r}")
        if fallback not in (*FALLBACKS, "brake"):
            raise ConfigError(f"fallback must be one of {(*FALLBACKS, 'brake')}, got {fallback!r}")
        if fallback == "brake" and not callable(getattr(gate, "brake", None)):
            raise ConfigError(
                "fallback='brake' needs a gate that can brake along a path (trajmem_models.safety."
                f"SafetyFilter), got {type(gate).__name__}"
            )
        self.fallback = fallback
        self.producer, self.memory, self.k = producer, memory, int(k)
        self.scorer, self.gate, self.tau = scorer, gate, float(tau)
        self.exclude_column = exclude_column

    def plan(self, batch: Any, context: Any = None) -> Plan:
        query = self.producer.produce(batch)
        exclude = None
        col = self.exclude_column
        if col is not None and col in self.memory.metadata and getattr(batch, col, None) is not None:
            exclude = {col: np.asarray(getattr(batch, col))}
        with warnings.catch_warnings():
            # the own log is excluded where the memory holds it; a held-out scene's log that the
            # memory does not hold is the planner's normal case, not a mistake to warn about
            warnings.simplefilter("ignore", ExclusionWarning)
            res = self.memory.search(query, self.k, exclude=exclude)
        if (self.scorer is not None or self.gate is not None) and context is None:
            raise ConfigError("a planner with a scorer or a gate needs the scene context")
        scores = res.scores.astype(np.float64) if self.scorer is None else self.scorer.score(res, context)
        probs = None if self.gate is None else self.gate.failure_probability(res, context)
        brake = self.fallback == "brake"
        sel = trajmem.select(
            res, scores=scores, failure_probability=probs, tau=self.tau,
            fallback="least_risk" if brake else self.fallback,
        )  # fmt: skip
        trajectory = sel.trajectories
        braked = np.zeros(len(trajectory), bool)
        if brake and sel.fell_back.any():
            trajectory = np.array(trajectory, copy=True)
            safety: Any = self.gate  # a gate that brakes, checked in __init__
            for b in np.flatnonzero(sel.fell_back):
                trajectory[b] = safety.brake(trajectory[b], context, int(b))
                braked[b] = True
        return Plan(
            braked=braked,
            trajectory=trajectory,
            id=sel.ids,
            rank=sel.index,
            score=sel.score,
            failure_probability=sel.failure_probability,
            fell_back=sel.fell_back,
            candidates=res,
            scores=np.asarray(scores),
            failure_probabilities=np.full(res.ids.shape, np.nan) if probs is None else probs,
        )
