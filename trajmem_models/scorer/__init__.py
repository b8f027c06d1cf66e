"""The selection stage of a retrieval planner: the scene scorer (a ``trajmem.Reranker``), the
feasibility gate (a ``trajmem.Gate``), their losses (:mod:`.losses`) and their training
(:mod:`.training`); the models and their checkpoints are in :mod:`.models`.

Scorer: candidate features (an MLP over the 8 poses, x/y divided by 64) and an ego adapter
(speed, command one-hot), then blocks of self-attention across the candidate set and
cross-attention to scene tokens (any scene-token backbone), with heads for NC, DAC, TTC, C, EP
and an aggregate (``ScorerConfig(layout="decoder")``, the default); or
``layout="single-head"``: one single-head cross-attention from each candidate to the scene
tokens, a feed-forward block and a two-layer MLP head per metric, each candidate scored on its
own (our reading of CLOVER's layout, :data:`.models.SCORER_LAYOUTS`).

Loss ``L_comp + 0.5·L_rank``: ``L_comp`` is the binary cross-entropy of every
head against its label (labels in {0, 0.5, 1}; the aggregate against PDMS; candidates that fail
comfort weigh 5× in the C term), ``L_rank`` the listwise cross-entropy between the softmax of
the aggregate at temperature 0.05 and the uniform distribution over the near-optimal candidates
(PDMS within 0.02 of the best of the set). With ``ScorerConfig(imitation=True)`` an imitation
logit is added, trained with the cross-entropy of its softmax over the set against
``softmax(−L2 / σ)`` (``labels["l2"]``: each candidate's mean distance to the logged future,
:func:`.losses.imitation_distances`; Hydra-MDP's and GTRS's imitation target).

With ``ScorerConfig(geometry=True)`` (beyond the paper) the scorer also reads each candidate's
geometry (:mod:`.geometry`): contact with constant-velocity forecasts of the live agents, the
clearance to them and the steps its footprint spends off the drivable area, given in
``SelectionContext.geometry`` as a :class:`~.geometry.GeometryContext` (computed for whatever
candidates are scored) or as the features.

Gate: the scorer's frozen candidate features, 7 kinematic features (ego speed, the first two
candidate speeds, signed and absolute initial speed mismatch, two finite-difference
accelerations), candidate-set self-attention, hidden 256, dropout 0.1; loss weighted BCE
(positive = failure, weight 8) + 0.3 × pairwise hinge ranking (margin 1.0) between failing and
passing candidates of a set. What fails: DAC < 1 (the paper's) or, with ``target="nc+dac"``,
NC < 1 or DAC < 1 (:func:`.losses.failures`). ``train_gate(pos_weight=1, select="log_loss")``
trains a gate whose probabilities are unbiased, kept at its best validation log-loss, for a
threshold chosen afterwards (after calibration, :class:`trajmem_models.calibration.PlattScaling`).

The decision of the cross-fit recipe as a planner's scorer and gate (:mod:`.fused`):
:class:`~.fused.FusedScorer` (GTRS's fused score over a scorer's metric probabilities and the
retrieval cosines), :class:`~.fused.CalibratedGate` (a Platt-scaled gate), saved and loaded
with the threshold as one directory (:func:`~.fused.save_selection`, :func:`~.fused.load_selection`).
"""

from .fused import CalibratedGate, FusedScorer, load_selection, save_selection
from .geometry import GEOMETRY_FEATURES, GeometryContext, SceneGeometry, candidate_geometry
from .losses import failures, gate_loss, imitation_distances, ranking_loss, scorer_loss
from .models import (
    HEADS,
    SCORER_LAYOUTS,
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
    "CalibratedGate",
    "FusedScorer",
    "load_selection",
    "save_selection",
    "GEOMETRY_FEATURES",
    "HEADS",
    "SCORER_LAYOUTS",
    "FeasibilityGate",
    "GeometryContext",
    "SceneGeometry",
    "SceneScorer",
    "ScorerConfig",
    "SelectionContext",
    "SelectionData",
    "SelectionTrainConfig",
    "candidate_geometry",
    "failures",
    "gate_loss",
    "imitation_distances",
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
