"""The selection stage of a retrieval planner: the scene scorer (a ``trajmem.Reranker``), the
feasibility gate (a ``trajmem.Gate``), their losses (:mod:`.losses`) and their training
(:mod:`.training`)."""

from .losses import failures, gate_loss, ranking_loss, scorer_loss
from .models import (
    HEADS,
    FeasibilityGate,
    SceneScorer,
    ScorerConfig,
    SelectionContext,
    kinematic_features,
    load_gate,
    load_scorer,
    save_module,
)
from .training import SelectionData, SelectionTrainConfig, selected_pdms, train_gate, train_scorer, two_phase

__all__ = [
    "HEADS",
    "FeasibilityGate",
    "SceneScorer",
    "ScorerConfig",
    "SelectionContext",
    "SelectionData",
    "SelectionTrainConfig",
    "failures",
    "gate_loss",
    "kinematic_features",
    "load_gate",
    "load_scorer",
    "ranking_loss",
    "save_module",
    "scorer_loss",
    "selected_pdms",
    "train_gate",
    "train_scorer",
    "two_phase",
]
