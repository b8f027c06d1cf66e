"""Coverage of held-out driving by a memory: how close its nearest trajectory comes.

A retrieval planner can only choose among what its memory holds ("if no feasible manoeuvre is
represented in the retrieved candidate pool, neither the scene scorer nor the feasibility gate
can synthesize one"): this measures that ceiling directly in trajectory space, whatever the
encoder or producer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .trajectory import as_trajectories

RADII = (0.5, 1.0, 2.0)


def nearest_errors(
    trajectories: object, queries: object, *, chunk: int = 2048
) -> tuple[np.ndarray, np.ndarray]:
    """Per query ``(B, T, 3)`` the minimum ADE and the minimum FDE (m) over the candidate
    ``trajectories (N, T, 3)`` (a memory's, a vocabulary's), brute force in row chunks (never a
    full query × candidate × T array). Returns two ``(B,)`` float64 arrays."""
    mem = as_trajectories(trajectories, "trajectories").astype(np.float64)[..., :2]
    q = as_trajectories(queries, "queries").astype(np.float64)[..., :2]
    best_ade = np.full(len(q), np.inf)
    best_fde = np.full(len(q), np.inf)
    for s in range(0, len(mem), chunk):
        d = np.linalg.norm(q[:, None] - mem[None, s : s + chunk], axis=-1)  # (B, C, T)
        best_ade = np.minimum(best_ade, d.mean(-1).min(1))
        best_fde = np.minimum(best_fde, d[..., -1].min(1))
    return best_ade, best_fde


def coverage_report(
    trajectories: object, queries: object, *, radii: Sequence[float] = RADII
) -> dict[str, float]:
    """Nearest-candidate ADE and FDE of held-out ``queries (B, T, 3)`` over candidate
    ``trajectories (N, T, 3)`` (mean, median, 90th percentile, metres) and coverage: the share
    of queries with a candidate within each ADE radius (``radii``, metres)."""
    ade, fde = nearest_errors(trajectories, queries)
    out = {"size": float(len(as_trajectories(trajectories, "trajectories")))}
    for name, v in (("ade", ade), ("fde", fde)):
        out[f"{name}_mean"] = float(v.mean())
        out[f"{name}_median"] = float(np.median(v))
        out[f"{name}_p90"] = float(np.quantile(v, 0.9))
    for r in radii:
        out[f"coverage@{r:g}m"] = float((ade <= r).mean())
    return out
