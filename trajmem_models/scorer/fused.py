"""The cross-fit selection recipe as a planner's scorer and gate, saved and loaded as one.

:class:`FusedScorer` (a ``trajmem.Reranker``) scores a candidate set with GTRS's inference rule,
``Σ_m w_m · log p̂_m + λ · log softmax(cos / T)`` (:func:`trajmem.gating.fuse_scores`) over a
:class:`~.models.SceneScorer`'s metric probabilities and the retrieval cosines;
:class:`CalibratedGate` (a ``trajmem.Gate``) is a gate whose failure probabilities are
Platt-scaled (:class:`trajmem_models.calibration.PlattScaling`, fitted on validation). With the
threshold ``tau`` chosen on validation, ``RetrievalPlanner(predictor, memory, scorer=fused,
gate=calibrated, tau=tau, fallback="least_risk")`` makes the choice ``bench_selection.py``
reports for the recipe. :func:`save_selection` writes scorer, gate, fusion setting, Platt
parameters and ``tau`` into one directory (safetensors + JSON, no pickle); :func:`load_selection`
reads them back.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajmem.errors import ConfigError
from trajmem.storage import atomic

from ..calibration import PlattScaling
from .models import FeasibilityGate, SceneScorer, load_gate, load_scorer, save_module

#: the file of a saved selection's decision (fusion, Platt scaling, threshold)
DECISION = "selection.json"


@dataclass(frozen=True, eq=False)
class FusedScorer:
    """``score(candidates, context) (B, K)``: the fused score of ``scorer``'s metric
    probabilities (every name of ``weights`` must be one of its outputs) and the candidates'
    retrieval cosines, with prior weight λ ``prior_weight`` and temperature ``temperature``."""

    scorer: SceneScorer
    weights: Mapping[str, float]
    prior_weight: float = 0.0
    temperature: float = 0.05

    def __post_init__(self) -> None:
        outputs = set(self.scorer.cfg.outputs)
        unknown = sorted(set(self.weights) - outputs)
        if unknown or not self.weights:
            raise ConfigError(
                f"weights must name some of the scorer's outputs {sorted(outputs)}, "
                f"got {dict(self.weights)!r}"
            )

    def score(self, candidates: Any, context: Any) -> np.ndarray:
        from trajmem.gating import fuse_scores

        probs = self.scorer.metric_probabilities(candidates, context)
        return fuse_scores(
            probs,
            dict(self.weights),
            np.asarray(candidates.scores),
            prior_weight=float(self.prior_weight),
            temperature=float(self.temperature),
        )


@dataclass(frozen=True, eq=False)
class CalibratedGate:
    """``failure_probability(candidates, context) (B, K)``: ``gate``'s, Platt-scaled."""

    gate: Any
    platt: PlattScaling

    def failure_probability(self, candidates: Any, context: Any) -> np.ndarray:
        return self.platt(self.gate.failure_probability(candidates, context))


def save_selection(
    directory: str | Path,
    scorer: FusedScorer,
    gate: CalibratedGate,
    tau: float,
    *,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``scorer`` (its model and fusion setting), ``gate`` (its model and Platt scaling)
    and the threshold ``tau`` into ``directory`` (``scorer/``, ``gate/`` and
    :data:`DECISION`, written last: a directory without it is no saved selection)."""
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0.0 <= float(tau) <= 1.0:
        raise ConfigError(f"tau must be a probability in [0, 1], got {tau!r}")
    if not isinstance(gate.gate, FeasibilityGate) or gate.gate.scorer is not scorer.scorer:
        raise ConfigError("the gate must be a FeasibilityGate on the fused scorer's own model")
    from dataclasses import asdict

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    (d / DECISION).unlink(missing_ok=True)  # an interrupted save leaves no stale decision behind
    save_module(scorer.scorer, d / "scorer", {"config": asdict(scorer.scorer.cfg)})
    g = gate.gate
    hidden = int(g.inp.out_features)
    save_module(g, d / "gate", {"hidden": hidden, "across_candidates": g.across_candidates})
    decision = {
        "weights": {k: float(v) for k, v in scorer.weights.items()},
        "prior_weight": float(scorer.prior_weight),
        "temperature": float(scorer.temperature),
        "platt": gate.platt.as_dict(),
        "tau": float(tau),
        **({"extra": dict(extra)} if extra else {}),
    }
    atomic.write_text(d / DECISION, json.dumps(decision, indent=1, default=str))
    return d


def load_selection(directory: str | Path) -> tuple[FusedScorer, CalibratedGate, float]:
    """``(scorer, gate, tau)`` saved by :func:`save_selection` in ``directory``."""
    d = Path(directory)
    if not (d / DECISION).is_file():
        raise ConfigError(f"{str(d)!r} holds no saved selection (no {DECISION})")
    try:
        decision = json.loads((d / DECISION).read_text())
        weights, platt, tau = decision["weights"], decision["platt"], float(decision["tau"])
        prior_weight, temperature = float(decision["prior_weight"]), float(decision["temperature"])
        a, b = float(platt["a"]), float(platt["b"])
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{str(d / DECISION)!r} is not a selection decision: {e}") from e
    model = load_scorer(d / "scorer")
    fused = FusedScorer(model, weights, prior_weight=prior_weight, temperature=temperature)
    return fused, CalibratedGate(load_gate(d / "gate", model), PlattScaling(a=a, b=b)), tau
