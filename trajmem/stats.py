"""Candidate-set statistics: what a retrieved top-K can reach."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import ConfigError, ShapeError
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
    ego_speed: object | None = None,
    diversity_k: int = 50,
    merge_radius: float = 0.1,
) -> dict[str, float]:
    """What a candidate set can reach, averaged over scenes (metres, m/s, m/s², rad/s).

    - ``minADE@k`` / ``minFDE@k`` for each ``k ≤ K`` in ``ks``;
    - ``coverage@Rm``: share of scenes with a candidate within ADE ``R`` (each of ``radii``);
    - ``best_rank_mean``: mean 1-based rank of the candidate of least ADE;
    - ``margin_top1_top2`` / ``margin_top1_topK``: retrieval-score gaps;
    - over the first ``diversity_k`` candidates: ``pairwise_ade`` (mean ADE between two
      candidates), ``endpoint_spread`` (mean distance of the endpoints to their centroid),
      ``distinct`` (candidates left after greedily merging those within ``merge_radius`` ADE of
      a better-ranked kept one) and ``duplicate_share`` (``1 − distinct / k``);
    - candidate kinematics from 0.5 s finite differences (the origin first): mean speed,
      mean of each candidate's peak |longitudinal acceleration|, |jerk|, |yaw rate|, and
      ``outside_comfort``, the share of candidates breaking a comfort bound of docs/conventions.md;
    - with ``ego_speed (B,)``: ``speed_mismatch``, mean |first-step speed − ego speed|.
    """
    from .kinematics import COMFORT, from_poses

    for name, values in (("ks", ks), ("diversity_k", [diversity_k])):
        try:
            bad = [v for v in values if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1]
        except TypeError:
            raise ConfigError(f"{name} must be positive integers, got {values!r}") from None
        if bad:
            raise ConfigError(f"{name} must be positive integers, got {bad[0]!r}")
    ade = candidate_ade(result, ground_truth)
    fde = candidate_fde(result, ground_truth)
    b, k = ade.shape
    out: dict[str, float] = {}
    for kk in ks:
        if kk <= k:
            out[f"minADE@{kk}"] = float(ade[:, :kk].min(1).mean())
            out[f"minFDE@{kk}"] = float(fde[:, :kk].min(1).mean())
    best = ade.min(1)
    for r in radii:
        out[f"coverage@{r:g}m"] = float((best <= r).mean())
    out["best_rank_mean"] = float(ade.argmin(1).mean() + 1)
    sc = result.scores.astype(np.float64)
    out["margin_top1_top2"] = float((sc[:, 0] - sc[:, 1]).mean()) if k > 1 else 0.0
    out["margin_top1_topK"] = float((sc[:, 0] - sc[:, -1]).mean())
    dk = min(diversity_k, k)
    cand = result.trajectories[:, :dk, :, :2].astype(np.float64)
    pair = np.linalg.norm(cand[:, :, None] - cand[:, None], axis=-1).mean(-1)  # (B, dk, dk)
    out["pairwise_ade"] = float(pair.sum((1, 2)).mean() / max(dk * (dk - 1), 1))
    ends = cand[:, :, -1]
    out["endpoint_spread"] = float(np.linalg.norm(ends - ends.mean(1, keepdims=True), axis=-1).mean())
    distinct = np.array([_greedy_distinct(pair[i], merge_radius) for i in range(b)])
    out["distinct"] = float(distinct.mean())
    out["duplicate_share"] = float(1.0 - distinct.mean() / dk)
    flat = result.trajectories.reshape(b * k, *result.trajectories.shape[2:])
    kin = from_poses(flat, dt=0.5)
    out["speed_mean"] = float(kin.speed.mean())
    out["peak_lon_accel_mean"] = float(np.abs(kin.lon_accel[:, 1:]).max(1).mean())
    out["peak_jerk_mean"] = float(np.abs(kin.jerk[:, 1:]).max(1).mean())
    out["peak_yaw_rate_mean"] = float(np.abs(kin.yaw_rate).max(1).mean())
    out["outside_comfort"] = float(1.0 - kin.within(COMFORT).mean())
    if ego_speed is not None:
        v = np.asarray(ego_speed, dtype=np.float64).reshape(-1)
        if v.shape != (b,):
            raise ShapeError(f"ego_speed must be ({b},), got shape {v.shape}")
        first = np.linalg.norm(result.trajectories[:, :, 0, :2], axis=-1) / 0.5
        out["speed_mismatch"] = float(np.abs(first - v[:, None]).mean())
    return out


def _greedy_distinct(pair_ade: np.ndarray, radius: float) -> int:
    kept: list[int] = []
    for j in range(len(pair_ade)):
        if all(pair_ade[j, i] > radius for i in kept):
            kept.append(j)
    return len(kept)


def nearest_by_ade(
    memory_trajectories: np.ndarray, queries: np.ndarray, *, chunk: int = 2048
) -> tuple[np.ndarray, np.ndarray]:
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


def neighbour_agreement(memory: Any, query: Any, ground_truth: object) -> dict[str, float]:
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
