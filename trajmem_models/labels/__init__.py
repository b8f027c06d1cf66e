"""Candidate labels: would each retrieved candidate collide, leave the road, come too close, be
uncomfortable, make progress?

- :class:`LabelProvider`: ``label(scene_time, candidates) -> Labels`` with sub-scores ``(B, K)``;
- :class:`~.pdm.PDMEvaluator`: the built-in evaluator for scenes of agent boxes and road
  geometry (:mod:`.scene`), tracking each candidate first (:mod:`.tracker`);
- :class:`~.navsim_scorer.NavsimScorer`: NAVSIM's own ``PDMSimulator`` + ``PDMScorer`` on the
  same scenes, where NAVSIM is installed (the reference the built-in evaluator is measured
  against);
- :mod:`.store`: labels on disk (HDF5) with their provenance.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

from ..scene.scene import Scene, load_scene, load_scenes, save_scene, scene_from_av2, scenes_from_scenarionet
from .pdm import FIELDS, VERSION, Labels, PDMEvaluator, epdm_score, pdm_score


def __getattr__(name: str) -> Any:
    if name == "NavsimScorer":  # imported on use: NAVSIM is optional
        from .navsim_scorer import NavsimScorer

        return NavsimScorer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@runtime_checkable
class LabelProvider(Protocol):
    """Sub-scores of the candidates ``(B, K, 8, 3)`` of B scene times."""

    version: str

    def label(self, scene_time: Sequence[Any], candidates: Any) -> Labels: ...


__all__ = [
    "FIELDS",
    "VERSION",
    "LabelProvider",
    "Labels",
    "NavsimScorer",
    "PDMEvaluator",
    "Scene",
    "load_scene",
    "save_scene",
    "load_scenes",
    "scene_from_av2",
    "scenes_from_scenarionet",
    "epdm_score",
    "pdm_score",
]
