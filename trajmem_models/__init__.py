"""trajmem_models: the learned parts of a retrieval planner, plugged into trajmem through its
small protocols (``QueryProducer``, ``Reranker``, ``Gate``).

- :mod:`.planner`: :class:`RetrievalPlanner`, search → score → gate → select;
- :mod:`.scorer`: the scene scorer and the feasibility gate, their losses and training;
- :mod:`.labels`: PDM labels (the built-in ``PDMEvaluator`` and NAVSIM's own ``NavsimScorer``);
- :mod:`.navsim`: the NAVSIM agent (``AutoJEPAAgent``);
- :mod:`.backbones`: scene-token backbones (V-JEPA 2 through transformers' ``VJEPA2Model``);
- :mod:`.feature_cache`: cached backbone tokens (clean and augmented views);
- :mod:`.intent`, :mod:`.losses`, :mod:`.training`: the JEPA intent predictor;
- :mod:`.occlusion`: the semantic occlusion analysis;
- :mod:`.kitti`: the real camera samples of a ``kitti_frames`` directory (docs/data.md).

Everything here needs the ``models`` extra (torch, transformers); names are imported on first
use, so ``import trajmem_models`` itself needs neither.
"""

from __future__ import annotations

import importlib
from typing import Any

_NAMES = {
    "RetrievalPlanner": "planner",
    "SceneScorer": "scorer",
    "FeasibilityGate": "scorer",
    "ScorerConfig": "scorer",
    "SelectionContext": "scorer",
    "train_scorer": "scorer",
    "train_gate": "scorer",
    "PDMEvaluator": "labels",
    "NavsimScorer": "labels",
    "VJEPA2Backbone": "backbones",
    "SceneBackbone": "backbones",
    "preprocess_frames": "backbones",
    "FeatureCache": "feature_cache",
    "build_feature_cache": "feature_cache",
    "AugmentConfig": "feature_cache",
    "IntentConfig": "intent",
    "IntentPredictor": "intent",
    "IntentBatch": "intent",
    "intent_loss": "losses",
    "train_intent": "training",
    "IntentTrainConfig": "training",
    "IntentSamples": "training",
    "occlusion_analysis": "occlusion",
    "load_kitti_frames": "kitti",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str) -> Any:
    if name in _NAMES:
        return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    raise AttributeError(f"module 'trajmem_models' has no attribute {name!r}")
