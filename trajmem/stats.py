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


def nearest_by_ade(memory_trajectories: np.ndarray, queries: np.ndarray, *, chunk: int = 2048):
    """Brute-force nearest memory row by ADE (m) for each query: ``(rows (B,), ade (B,))``.

    Computed in memory-row chunks, never a full ``B × N × T`` array. Ties go to the lower row.
    """
    mem = np.asarray(memory_trajectories, dtype=np.float64)[..., :2]
    q = np.asarray(queries, dtype=np.float64)[..., :2]
    best = np.full(len(q), np.inf)
    rows = np.zeros(len(q), dtype=np.int64)
    for s in range(0, len(mem), chunk):
        block = mem[s : s + chunk]
        d = np.linalg.norm(q[:, None] - block[None], axis=-1).mean(-1)  # (B, C)
        j = d.argmin(1)
        v = d[np.arange(len(q)), j]
        better = v < best
        best[better], rows[better] = v[better], j[better] + s
    return rows, best


def neighbour_agreement(memory, query, ground_truth: object) -> dict[str, float]:
    """Is a latent space fit for retrieval? For held-out queries (their ``Query`` and their
    ground-truth trajectories ``(B, T, 3)``): how often the nearest memory entry by key cosine
    is also the nearest by ADE (``agreement``; an ADE tie within 1 mm counts), the mean ADE (m)
    of the cosine top-1 (``ade_cosine_top1``), the mean true minimum ADE (``ade_min``), and their
    difference (``excess_ade``)."""
    gt = as_trajectories(ground_truth, "ground_truth")
    res = memory.search(query, 1)
    if len(res) != len(gt):
        raise ShapeError(f"{len(res)} queries but {len(gt)} ground-truth trajectories")
    ade_cos = np.linalg.norm(res.trajectories[:, 0, :, :2] - gt[..., :2], axis=-1).mean(-1)
    _, ade_min = nearest_by_ade(memory.trajectories, gt)
    agree = ade_cos <= ade_min + 1e-3
    return {
        "agreement": float(agree.mean()),
        "ade_cosine_top1": float(ade_cos.mean()),
        "ade_min": float(ade_min.mean()),
        "excess_ade": float((ade_cos - ade_min).mean()),
    }
