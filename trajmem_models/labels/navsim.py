"""NAVSIM's own PDM scorer as a :class:`LabelProvider`, where NAVSIM is installed.

NAVSIM scores a proposal against its metric cache (nuPlan maps, the PDM-Closed reference and
the observations of a scene token). This adapter turns trajmem candidates (ego frame, 0.5 s
steps, 8 poses) into NAVSIM ``Trajectory`` objects and calls ``pdm_score`` for each; without
NAVSIM (or its metric cache) it raises a clear :class:`~trajmem.errors.ConfigError` when it is
built, never at ``import trajmem_models``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trajmem.errors import ConfigError, ShapeError

from .pdm import FIELDS, Labels

VERSION = "navsim-pdm"
_MISSING = (
    "the NAVSIM adapter needs NAVSIM (https://github.com/autonomousvision/navsim, with nuPlan "
    "devkit) and a metric cache built by it; install NAVSIM and pass metric_cache_path=, or use "
    "the built-in trajmem_models.labels.PDMEvaluator on scenes of agent boxes and road geometry"
)


def navsim_available() -> bool:
    try:
        import navsim.evaluate.pdm_score  # noqa: F401
    except ImportError:
        return False
    return True


class NavsimLabelProvider:
    """Labels from NAVSIM's ``pdm_score`` for scene tokens of a NAVSIM metric cache."""

    version = VERSION

    def __init__(self, metric_cache_path: str | Path, *, scorer_config: Any = None) -> None:
        try:
            from navsim.common.dataclasses import Trajectory
            from navsim.evaluate.pdm_score import pdm_score
            from navsim.planning.metric_caching.metric_cache_loader import MetricCacheLoader
            from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import (
                PDMScorer,
                PDMScorerConfig,
            )
            from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
        except ImportError as exc:
            raise ConfigError(f"{_MISSING} ({exc})") from None
        path = Path(metric_cache_path)
        if not path.exists():
            raise ConfigError(f"no NAVSIM metric cache at {str(path)!r}")
        self._trajectory = Trajectory
        self._pdm_score = pdm_score
        self._loader = MetricCacheLoader(path)
        self._sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
        self._scorer = PDMScorer(self._sampling, scorer_config or PDMScorerConfig())
        from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator

        self._simulator = PDMSimulator(self._sampling)

    def label(self, scene_time: Sequence[str], candidates: Any) -> Labels:
        """``scene_time``: B NAVSIM scene tokens; ``candidates (B, K, 8, 3)``."""
        cand = np.asarray(candidates, np.float32)
        if cand.ndim != 4 or cand.shape[2:] != (8, 3):
            raise ShapeError(f"candidates must be (B, K, 8, 3), got {cand.shape}")
        out = {f: np.zeros(cand.shape[:2], np.float32) for f in FIELDS}
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

        sampling = TrajectorySampling(num_poses=8, interval_length=0.5)
        for b, token in enumerate(scene_time):
            cache = self._loader.get_from_token(token)
            for k in range(cand.shape[1]):
                res = self._pdm_score(
                    metric_cache=cache,
                    model_trajectory=self._trajectory(cand[b, k], sampling),
                    future_sampling=self._sampling,
                    simulator=self._simulator,
                    scorer=self._scorer,
                )
                out["nc"][b, k] = res.no_at_fault_collisions
                out["dac"][b, k] = res.drivable_area_compliance
                out["ttc"][b, k] = res.time_to_collision_within_bound
                out["c"][b, k] = res.comfort
                out["ep"][b, k] = res.ego_progress
                out["pdms"][b, k] = res.score
                out["ddc"][b, k] = getattr(res, "driving_direction_compliance", np.nan)
                out["lk"][b, k] = np.nan
                out["progress"][b, k] = np.nan
        return Labels(**out)
