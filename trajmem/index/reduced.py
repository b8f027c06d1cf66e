"""The reduced index: an exact search of a PCA projection of the centred keys for a shortlist
of αK rows, then the canonical float64 re-score with the full keys.

Keys of real trajectories are a function of 16 numbers, so they lie close to a low-dimensional
subspace. Scores decompose exactly as ``q·k = q·μ + q·(k − μ)``; the first term is the same for
every row, and the second is approximated by ``(P q)·z_k`` with ``z_k = P (k − μ)`` — the query
is projected uncentred (centring it instead would add a per-key bias). Whenever the shortlist
holds the true top-K, the result is bit-identical to exact search.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from ..errors import ConfigError, InvalidKError
from .base import Capabilities, SearchParams, Shortlists
from .bench import recall_at_k  # noqa: F401  (re-exported)
from .filters import RowFilter

#: Projection dimensions tried when the dimension is chosen from a target recall.
TUNE_DIMS = (16, 32, 64, 128, 256)
#: Rows within this (relative) distance of the m-th projected score also join the shortlist,
#: so duplicated keys tying at its edge are all re-scored and ties go to the lowest id.
TIE_SLACK = 1e-6
#: How much more a re-scored byte costs than a streamed one: a re-scored row is a random gather
#: widened to float64, the projected scan a stream (the measurement: docs/design/rescore.md).
RESCORE_WEIGHT = 12.0


@dataclass(repr=False)
class ReducedIndex:
    """PCA projection ``components (dim, d)`` of the centred keys, projected keys ``z (N, dim)``
    float32, and the shortlist factor ``alpha`` (shortlist = ``ceil(alpha·K)`` rows)."""

    mean: np.ndarray
    components: np.ndarray
    z: np.ndarray
    alpha: float
    name: str = "reduced"

    tuning: tuple[dict, ...] = ()
    #: per-call parameters: ``alpha`` (the shortlist is ``ceil(alpha·K)`` rows)
    params_type: ClassVar[type[SearchParams]] = SearchParams
    #: approximate: the shortlist is the best ``ceil(alpha·K)`` rows by projection (recall tuned)
    capabilities: ClassVar[Capabilities] = Capabilities(exact=False, persists=True)

    def __repr__(self) -> str:
        return (
            f"ReducedIndex({self.name!r}: {len(self.z):,} keys of {self.components.shape[1]:,} dims "
            f"projected to {self.components.shape[0]}, alpha {self.alpha:g}, {self.z.nbytes / 1e6:,.1f} MB)"
        )

    @classmethod
    def build(
        cls,
        keys: np.ndarray,
        *,
        dim: int | None = None,
        alpha: float | None = None,
        target_recall: float = 0.999,
        k: int = 300,
        queries: np.ndarray | None = None,
        holdout: int = 256,
        max_alpha: float = 8.0,
        headroom: float = 1.25,
        sample: int = 20000,
        seed: int = 42,
    ) -> ReducedIndex:
        """Fit the projection on up to ``sample`` rows (seeded) and project every key.

        With ``dim`` and ``alpha`` both given they are used as they are. Otherwise they are
        chosen from ``target_recall`` of the top-``k`` measured on held-out queries: ``queries
        (Q, d)`` unit float32 keys if given, else ``holdout`` memory rows (seeded), each
        searching the memory without itself. Of the dimensions in :data:`TUNE_DIMS` (or the
        one given) and the smallest α ≤ ``max_alpha`` reaching the target with each, the pair
        of least cost wins (``N·dim`` streamed floats + :data:`RESCORE_WEIGHT` × ``α·k·d``
        re-scored floats), and its α is multiplied by ``headroom`` (the tuning queries are a sample,
        and holdout rows are not the user's queries); ``tuning`` records every measured pair.
        """
        from .._optional import require

        PCA = require("sklearn.decomposition", "reduced", "the reduced index").PCA

        n, d = keys.shape
        if dim is not None and (
            isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or not 1 <= dim <= min(d, n)
        ):
            raise ConfigError(f"dim must be in 1..{min(d, n)}, got {dim!r}")
        for name, v in (("alpha", alpha), ("max_alpha", max_alpha)):
            if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(f"{name} must be a number >= 1, got {v!r}")
        if not (isinstance(target_recall, (int, float)) and 0 < target_recall <= 1):
            raise ConfigError(f"target_recall must be in (0, 1], got {target_recall!r}")
        tune = dim is None or alpha is None
        dims = [int(dim)] if dim is not None else [x for x in TUNE_DIMS if x <= min(d, n)] or [min(d, n)]
        top = max(dims)
        rng = np.random.default_rng(seed)
        rows = np.sort(rng.choice(n, size=min(sample, n), replace=False))
        mean = np.zeros(d)
        for s in range(0, n, 16384):
            mean += keys[s : s + 16384].sum(0, dtype=np.float64)
        mean /= n
        pca = PCA(
            n_components=top,
            svd_solver="randomized" if top < min(d, len(rows)) // 2 else "full",
            random_state=seed,
        )
        pca.fit(np.asarray(keys[rows], dtype=np.float64) - mean)
        comp = pca.components_.astype(np.float32)
        z = np.empty((n, top), np.float32)
        mean32 = mean.astype(np.float32)
        for s in range(0, n, 16384):
            z[s : s + 16384] = (keys[s : s + 16384] - mean32) @ comp.T
        tuning: tuple[dict, ...] = ()
        if tune:
            tuning = _tune(keys, comp, z, dims, k, queries, holdout, target_recall, max_alpha, alpha, seed)
            feasible = [t for t in tuning if t["alpha"] is not None]
            if not feasible:
                best = max(tuning, key=lambda t: t["recall"])
                raise ConfigError(
                    f"no projection of {dims} reaches recall@{k} = {target_recall} with alpha <= "
                    f"{max_alpha} (best: {best['recall']:.4f} at dim {best['dim']}); raise max_alpha "
                    "or lower target_recall"
                )
            pick = min(feasible, key=lambda t: t["cost"])
            dim, alpha = pick["dim"], pick["alpha"] if alpha is not None else pick["alpha"] * headroom
        assert dim is not None and alpha is not None  # given, or chosen by the tuning above
        dim = int(dim)
        return cls(
            mean=mean,
            components=np.ascontiguousarray(comp[:dim]),
            z=np.ascontiguousarray(z[:, :dim]),
            alpha=float(alpha),
            tuning=tuning,
        )

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        a = self.alpha if params is None or params.alpha is None else float(params.alpha)
        m = int(min(len(self.z), np.ceil(a * k)))
        pq = np.ascontiguousarray(queries32 @ self.components.T)  # (B, dim): the query projected uncentred
        return _blocked_shortlists(self.z, pq, k, m, row_filter, self.max_row_norm)

    @cached_property
    def max_row_norm(self) -> float:
        """The largest norm of a projected key (bounds every projected score), computed once."""
        peak, step = 0.0, 1 << 16
        for s in range(0, len(self.z), step):
            part = self.z[s : s + step]
            peak = max(peak, float(np.sqrt(np.einsum("ij,ij->i", part, part).max())))
        return peak

    def dense_shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        alpha: float | None = None,
    ) -> Shortlists:
        """The same shortlists from one dense ``(B, N)`` score matrix and an argpartition —
        the reference the blocked scan is tested against (memory grows with B·N)."""
        m = int(min(len(self.z), np.ceil((self.alpha if alpha is None else alpha) * k)))
        pq = queries32 @ self.components.T
        approx = pq @ self.z.T  # (B, N); q·μ is common to every row and dropped
        n = approx.shape[1]
        if row_filter is not None:
            row_filter.apply(approx, 0)
            finite = np.isfinite(approx).sum(1)
            if (finite < k).any():
                raise InvalidKError(f"k={k} exceeds the rows left after exclusions ({int(finite.min())})")
        part = np.argpartition(approx, n - m, axis=1)[:, n - m :]
        out = Shortlists()
        out.likely = []
        for i, p in enumerate(part):
            edge = approx[i, p].min()
            p = np.flatnonzero(approx[i] >= edge - TIE_SLACK * max(1.0, abs(float(edge))))
            p = p[np.isfinite(approx[i, p])] if row_filter is not None else p
            v = approx[i, p]
            out.append(p)
            out.likely.append(v >= np.partition(v, len(v) - k)[len(v) - k])
        return out

    @property
    def nbytes(self) -> int:
        return self.z.nbytes + self.components.nbytes + self.mean.nbytes


def _tune(keys, comp, z, dims, k, queries, holdout, target, max_alpha, alpha, seed) -> tuple[dict, ...]:
    """Measure, for each projection dimension, the smallest shortlist factor reaching ``target``."""
    from .canonical import canonical_topk
    from .flat import flat_shortlists

    n, d = keys.shape
    if queries is None:
        rng = np.random.default_rng(seed + 1)
        qrows = np.sort(rng.choice(n, size=min(holdout, n), replace=False))
        q = np.asarray(keys[qrows], np.float32)
        excl = RowFilter(rows=tuple(np.array([r]) for r in qrows))
    else:
        q = np.ascontiguousarray(queries, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != d:
            raise ConfigError(f"tuning queries must have shape (Q, {d}), got {q.shape}")
        qrows, excl = None, None
    k = int(min(k, n - (1 if qrows is not None else 0)))
    short = flat_shortlists(keys, q, k, row_filter=excl)
    exact, _ = canonical_topk(keys, short, q.astype(np.float64), np.arange(n), k)
    pq = q @ comp.T
    out = []
    for dim in dims:
        approx = pq[:, :dim] @ z[:, :dim].T  # (Q, N)
        if qrows is not None:
            approx[np.arange(len(q)), qrows] = -np.inf
        # rank of every exact top-k row among the approximate scores (0 = first)
        srt = np.sort(approx, axis=1)
        ranks = np.stack(
            [n - np.searchsorted(srt[i], approx[i, exact[i]], side="left") - 1 for i in range(len(q))]
        )
        need = np.sort(ranks.ravel())
        # the shortlist of m rows holds every exact row of rank < m: recall(m) = share of ranks < m
        m_needed = int(need[min(len(need) - 1, int(np.ceil(target * len(need))) - 1)]) + 1
        a_needed = max(1.0, float(np.ceil(100 * m_needed / k) / 100))
        if alpha is not None:
            a_use = float(alpha)
        else:
            a_use = a_needed if a_needed <= max_alpha else None  # type: ignore[assignment]
        m = int(np.ceil((a_use if a_use is not None else max_alpha) * k))
        out.append(
            {
                "dim": int(dim),
                "alpha": a_use,
                "recall": float((ranks < m).mean()),
                "alpha_needed": a_needed,
                "bytes_per_query": int(4 * (n * dim + m * d)),
                # cost: re-scored rows are random gathers widened to float64 (RESCORE_WEIGHT)
                "cost": int(4 * (n * dim + RESCORE_WEIGHT * m * d)),
            }
        )
    if alpha is not None:
        out = [t if t["recall"] >= target else {**t, "alpha": None} for t in out]  # type: ignore[dict-item]
    return tuple(out)


def _blocked_shortlists(
    z: np.ndarray, pq: np.ndarray, k: int, m: int, row_filter: RowFilter | None, z_norm: float
) -> Shortlists:
    """Per query the ``m`` rows of best projected score (and every row tying with the m-th
    within :data:`TIE_SLACK`), scanning ``z`` in blocks with a running top-m pool — memory
    O(block·B + B·m), not O(B·N) — plus the mask of the ``k`` best by projection among them."""
    from .flat import scan

    # the pool keeps everything within an absolute slack of the running m-th score; the dense
    # rule's relative slack at the final edge is at most TIE_SLACK·max(1, |score|) with
    # |score| <= |Pq|·max|z_row|, so this band holds every row that rule keeps
    bound = float(np.linalg.norm(pq, axis=1).max()) * z_norm
    pool = scan(z, pq, m, np.float32(2 * TIE_SLACK * max(1.0, bound)), row_filter=row_filter)
    out = Shortlists()
    out.likely = []
    for rows, v in pool.shortlists_with_scores():
        if len(rows) < k:
            raise InvalidKError(f"k={k} exceeds the rows left after exclusions ({len(rows)})")
        edge = np.partition(v, len(v) - min(m, len(v)))[len(v) - min(m, len(v))]
        keep = v >= edge - TIE_SLACK * max(1.0, abs(float(edge)))
        rows, v = rows[keep], v[keep]
        order = np.argsort(rows, kind="stable")  # ascending rows, as the dense scan gives them
        rows, v = rows[order], v[order]
        out.append(rows)
        out.likely.append(v >= np.partition(v, len(v) - k)[len(v) - k])
    return out
