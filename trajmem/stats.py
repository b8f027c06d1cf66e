"""Candidate-set statistics: what a retrieved top-K can reach."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import ShapeError
from .result import SearchResult
from .trajectory import as_trajectories

DEFAULT_KS = (1, 5, 10, 50, 100, 200, 300)
COVERAGE_RADII = (0.5, 1.0, 2.0)


def candidate_ade(result: SearchResult, ground_truth: object) -> np.ndarray:
    """``(B, K)`` ADE (m) of every candidate against its scene's ground truth ``(B, T, 3)``."""
    gt = as_trajectories(ground_truth, "ground_truth")
    if gt.shape[0] != len(result) or gt.shape[1] != result.trajectories.shape[2]:
        raise ShapeError(
            f"ground_truth must be ({len(result)}, {result.trajectories.shape[2]}, 3), got {gt.shape}"
        )
    d = result.trajectories[..., :2] - gt[:, None, :, :2]
    return np.linalg.norm(d, axis=-1).mean(-1)


def candidate_fde(result: SearchResult, ground_truth: object) -> np.ndarray:
    gt = as_trajectories(ground_truth, "ground_truth")
    d = result.trajectories[:, :, -1, :2] - gt[:, None, -1, :2]
    return np.linalg.norm(d, axis=-1)


def candidate_stats(
    result: SearchResult,
    ground_truth: object,
    *,
    ks: Sequence[int] = DEFAULT_KS,
    radii: Sequence[float] = COVERAGE_RADII,
) -> dict[str, float]:
    """minADE@k / minFDE@k (m, mean over scenes) for each ``k ≤ K`` in ``ks``, the share of
    scenes with a candidate within each ADE radius (m), and the mean rank of the best one."""
    ade = candidate_ade(result, ground_truth)
    fde = candidate_fde(result, ground_truth)
    out: dict[str, float] = {}
    for k in ks:
        if k <= result.k:
            out[f"minADE@{k}"] = float(ade[:, :k].min(1).mean())
            out[f"minFDE@{k}"] = float(fde[:, :k].min(1).mean())
    best = ade.min(1)
    for r in radii:
        out[f"coverage@{r:g}m"] = float((best <= r).mean())
    out["best_rank_mean"] = float(ade.argmin(1).mean() + 1)
    return out
