"""The reduced index: an exact search of a PCA projection of the centred keys for a shortlist
of αK rows, then the canonical float64 re-score with the full keys.

Keys of real trajectories are a function of 16 numbers, so they lie close to a low-dimensional
subspace. Scores decompose exactly as ``q·k = q·μ + q·(k − μ)``; the first term is the same for
every row, and the second is approximated by ``(P q)·z_k`` with ``z_k = P (k − μ)`` — the query
is projected uncentred (centring it instead would add a per-key bias). Whenever the shortlist
holds the true top-K, the result is bit-identical to exact search.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, InvalidKError
from .base import RowFilter


def recall_at_k(approx_ids: np.ndarray, exact_ids: np.ndarray) -> float:
    """Mean share of the exact top-K ids that the approximate top-K holds, ``(B, K)`` each."""
    a, e = np.asarray(approx_ids), np.asarray(exact_ids)
    if a.shape != e.shape:
        raise ConfigError(f"approx {a.shape} and exact {e.shape} ids must have one shape")
    return float(np.mean([len(np.intersect1d(x, y)) / e.shape[1] for x, y in zip(a, e)]))


@dataclass
class ReducedIndex:
    """PCA projection ``components (dim, d)`` of the centred keys, projected keys ``z (N, dim)``
    float32, and the shortlist factor ``alpha`` (shortlist = ``ceil(alpha·K)`` rows)."""

    mean: np.ndarray
    components: np.ndarray
    z: np.ndarray
    alpha: float
    name: str = "reduced"

    @classmethod
    def build(
        cls, keys: np.ndarray, *, dim: int = 128, alpha: float = 2.0, sample: int = 20000, seed: int = 42
    ) -> ReducedIndex:
        """Fit the projection on up to ``sample`` rows (seeded) and project every key."""
        from sklearn.decomposition import PCA

        n, d = keys.shape
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or not 1 <= dim <= min(d, n):
            raise ConfigError(f"dim must be in 1..{min(d, n)}, got {dim!r}")
        if not (isinstance(alpha, (int, float)) and alpha >= 1):
            raise ConfigError(f"alpha must be a number >= 1, got {alpha!r}")
        rng = np.random.default_rng(seed)
        rows = np.sort(rng.choice(n, size=min(sample, n), replace=False))
        mean = np.zeros(d)
        for s in range(0, n, 16384):
            mean += keys[s : s + 16384].sum(0, dtype=np.float64)
        mean /= n
        pca = PCA(
            n_components=int(dim),
            svd_solver="randomized" if dim < min(d, len(rows)) // 2 else "full",
            random_state=seed,
        )
        pca.fit(np.asarray(keys[rows], dtype=np.float64) - mean)
        comp = pca.components_.astype(np.float32)
        z = np.empty((n, int(dim)), np.float32)
        mean32 = mean.astype(np.float32)
        for s in range(0, n, 16384):
            z[s : s + 16384] = (keys[s : s + 16384] - mean32) @ comp.T
        return cls(mean=mean, components=comp, z=z, alpha=float(alpha))

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        alpha: float | None = None,
    ) -> Sequence[np.ndarray]:
        a = self.alpha if alpha is None else float(alpha)
        m = int(min(len(self.z), np.ceil(a * k)))
        pq = queries32 @ self.components.T  # (B, dim): the query projected uncentred
        approx = pq @ self.z.T  # (B, N); q·μ is common to every row and dropped
        if row_filter is not None:
            row_filter.apply(approx, 0)
        finite = np.isfinite(approx).sum(1)
        if (finite < k).any():
            raise InvalidKError(f"k={k} exceeds the rows left after exclusions ({int(finite.min())})")
        part = np.argpartition(-approx, m - 1, axis=1)[:, :m]
        return [p[np.isfinite(approx[i, p])] for i, p in enumerate(part)]

    @property
    def nbytes(self) -> int:
        return self.z.nbytes + self.components.nbytes + self.mean.nbytes
