"""Coverage of held-out driving by a memory: how close its nearest trajectory comes.

A retrieval planner can only choose among what its memory holds ("if no feasible manoeuvre is
represented in the retrieved candidate pool, neither the scene scorer nor the feasibility gate
can synthesize one"): this measures that ceiling directly in trajectory space, whatever the
encoder or producer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import ConfigError, EmptyInputError, ShapeError
from .trajectory import as_trajectories

RADII = (0.5, 1.0, 2.0)


def _log_codes(memory_logs: object, query_logs: object, n: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer codes of both log columns in one vocabulary (−1 on the query side: no such log)."""
    mem = np.asarray(memory_logs).astype(str).reshape(-1)
    qry = np.asarray(query_logs).astype(str).reshape(-1)
    if mem.shape != (n,) or qry.shape != (b,):
        raise ShapeError(f"memory_logs must be ({n},) and query_logs ({b},), got {mem.shape} and {qry.shape}")
    uniq, mcodes = np.unique(mem, return_inverse=True)
    pos = np.clip(np.searchsorted(uniq, qry), 0, max(len(uniq) - 1, 0))
    qcodes = np.where(uniq[pos] == qry, pos, -1) if len(uniq) else np.full(b, -1)
    return mcodes.reshape(-1), qcodes


def nearest_errors(
    trajectories: object,
    queries: object,
    *,
    chunk: int = 2048,
    memory_logs: object = None,
    query_logs: object = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per query ``(B, T, 3)`` the minimum ADE and the minimum FDE (m) over the candidate
    ``trajectories (N, T, 3)`` (a memory's, a vocabulary's), brute force in row chunks (never a
    full query × candidate × T array). With ``memory_logs (N,)`` and ``query_logs (B,)`` a
    query never counts a candidate of its own log (as ``search(exclude={"log": ...})``); a query
    left with no candidate is an error. Returns two ``(B,)`` float64 arrays."""
    mem = as_trajectories(trajectories, "trajectories").astype(np.float64)[..., :2]
    q = as_trajectories(queries, "queries").astype(np.float64)[..., :2]
    if (memory_logs is None) != (query_logs is None):
        raise ConfigError("pass both memory_logs and query_logs (or neither)")
    codes = None
    if memory_logs is not None:
        codes = _log_codes(memory_logs, query_logs, len(mem), len(q))
    best_ade = np.full(len(q), np.inf)
    best_fde = np.full(len(q), np.inf)
    for s in range(0, len(mem), chunk):
        d = np.linalg.norm(q[:, None] - mem[None, s : s + chunk], axis=-1)  # (B, C, T)
        ade, fde = d.mean(-1), d[..., -1]
        if codes is not None:
            own = codes[0][None, s : s + chunk] == codes[1][:, None]
            ade[own], fde[own] = np.inf, np.inf
        best_ade = np.minimum(best_ade, ade.min(1))
        best_fde = np.minimum(best_fde, fde.min(1))
    if len(q) and not np.isfinite(best_ade).all():
        worst = int(np.flatnonzero(~np.isfinite(best_ade))[0])
        raise EmptyInputError(f"query {worst} has no candidate outside its own log")
    return best_ade, best_fde


def coverage_report(
    trajectories: object,
    queries: object,
    *,
    radii: Sequence[float] = RADII,
    memory_logs: object = None,
    query_logs: object = None,
) -> dict[str, float]:
    """Nearest-candidate ADE and FDE of held-out ``queries (B, T, 3)`` over candidate
    ``trajectories (N, T, 3)`` (mean, median, 90th percentile, metres) and coverage: the share
    of queries with a candidate within each ADE radius (``radii``, metres). ``memory_logs`` and
    ``query_logs`` leave out each query's own log (:func:`nearest_errors`)."""
    ade, fde = nearest_errors(trajectories, queries, memory_logs=memory_logs, query_logs=query_logs)
    out = {"size": float(len(as_trajectories(trajectories, "trajectories")))}
    for name, v in (("ade", ade), ("fde", fde)):
        out[f"{name}_mean"] = float(v.mean())
        out[f"{name}_median"] = float(np.median(v))
        out[f"{name}_p90"] = float(np.quantile(v, 0.9))
    for r in radii:
        out[f"coverage@{r:g}m"] = float((ade <= r).mean())
    return out
