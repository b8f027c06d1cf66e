"""Memory construction: near-duplicate merging, k-means vocabularies, kinematic augmentation.

Planners of this family build candidate sets differently: all recorded trajectories
(Auto-JEPA), k-means centres (Hydra-MDP, GTRS, VADv2: 256 to 16,384), a few anchors
(DiffusionDrive). These functions make each kind from recorded trajectories ``(N, T, 3)``,
keeping provenance, so :mod:`trajmem.coverage` can tell which covers driving best for its size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ._progress import bar_disable
from .errors import ConfigError
from .kinematics import COMFORT, ComfortBounds, from_poses
from .trajectory import as_trajectories, derive_heading

#: FAISS's k-means warns below 39 training points per centre; so do we, with an error.
MIN_POINTS_PER_CENTRE = 39


@dataclass(frozen=True)
class Merge:
    """Result of merging: ``keep (M,)`` rows kept (ascending), ``assign (N,)`` the kept row each
    input row merged into, ``counts (M,)`` how many input rows each kept row stands for."""

    keep: np.ndarray
    assign: np.ndarray
    counts: np.ndarray


def merge_near_duplicates(trajectories: object, tolerance: float, *, progress: bool = False) -> Merge:
    """Greedy leader merging in row order: a row joins the first kept row within ADE
    ``≤ tolerance`` metres, else it is kept. Exact (every candidate pair is checked by ADE) and
    without an N×N matrix: ADE ≤ τ implies the mean points of two trajectories lie within τ, so
    only kept rows in the 3×3 neighbouring cells of a τ-grid of mean points are compared.
    Kept rows are pairwise more than τ apart, so merging again changes nothing."""
    traj = as_trajectories(trajectories)
    if not (isinstance(tolerance, (int, float)) and np.isfinite(tolerance) and tolerance >= 0):
        raise ConfigError(f"tolerance must be a finite number of metres >= 0, got {tolerance!r}")
    xy = traj[..., :2].astype(np.float64)
    n = len(xy)
    centre = xy.mean(1)
    cell = max(float(tolerance), 1e-9)
    keys = np.floor(centre / cell).astype(np.int64)
    grid: dict[tuple[int, int], list[int]] = {}
    assign = np.empty(n, dtype=np.int64)
    kept: list[int] = []
    for i in tqdm(range(n), desc="merging", disable=bar_disable(progress), leave=False):
        cx, cy = keys[i]
        cands = [j for dx in (-1, 0, 1) for dy in (-1, 0, 1) for j in grid.get((cx + dx, cy + dy), ())]
        target = -1
        if cands:
            cands.sort()  # the first kept row wins, whatever the cell
            c = np.array(cands)
            ade = np.linalg.norm(xy[c] - xy[i], axis=-1).mean(-1)
            hit = np.flatnonzero(ade <= tolerance)
            if len(hit):
                target = int(c[hit[0]])
        if target < 0:
            kept.append(i)
            grid.setdefault((int(cx), int(cy)), []).append(i)
            target = i
        assign[i] = target
    keep = np.array(kept, dtype=np.int64)
    counts = np.bincount(np.searchsorted(keep, assign), minlength=len(keep)).astype(np.int64)
    return Merge(keep=keep, assign=assign, counts=counts)


@dataclass(frozen=True)
class Vocabulary:
    """k-means centres ``(K, T, 3)`` with ``sizes (K,)`` (members per centre) and ``assign (N,)``."""

    centres: np.ndarray
    sizes: np.ndarray
    assign: np.ndarray
    backend: str


def kmeans_vocabulary(
    trajectories: object,
    k: int,
    *,
    seed: int = 42,
    space: str = "trajectory",
    encoder: Any = None,
    niter: int = 25,
    backend: str = "auto",
) -> Vocabulary:
    """A k-means vocabulary of ``k`` centres, seeded.

    ``space="trajectory"`` clusters the flattened x, y (metres) and returns the centroids (their
    headings derived from the motion); ``space="key"`` clusters the encoder's keys and returns
    the member nearest each centroid. FAISS's k-means is used where installed
    (``backend="faiss"``), else scikit-learn's MiniBatchKMeans (``"sklearn"``). ``k`` must leave
    at least 39 trajectories per centre.
    """
    traj = as_trajectories(trajectories)
    n = len(traj)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ConfigError(f"k must be a positive integer, got {k!r}")
    if k * MIN_POINTS_PER_CENTRE > n:
        raise ConfigError(
            f"k={k} centres need at least {k * MIN_POINTS_PER_CENTRE} trajectories "
            f"({MIN_POINTS_PER_CENTRE} per centre, as FAISS's k-means wants); got {n}: "
            f"use k <= {n // MIN_POINTS_PER_CENTRE}"
        )
    if space not in ("trajectory", "key"):
        raise ConfigError(f"space must be 'trajectory' or 'key', got {space!r}")
    if space == "key":
        if encoder is None:
            raise ConfigError("space='key' needs the encoder whose keys are clustered")
        x = encoder.keys(traj)
    else:
        x = np.ascontiguousarray(traj[..., :2].reshape(n, -1), dtype=np.float32)
    use = backend
    if backend == "auto":
        try:
            import faiss  # noqa: F401

            use = "faiss"
        except ImportError:
            use = "sklearn"
    if use == "faiss":
        from ._optional import require

        faiss = require("faiss", "faiss", "k-means with backend='faiss'")

        km = faiss.Kmeans(x.shape[1], int(k), niter=niter, seed=seed, verbose=False, spherical=space == "key")
        km.train(x)
        cent = np.asarray(km.centroids, np.float32)
        _, assign = km.index.search(x, 1)
        assign = assign[:, 0].astype(np.int64)
    elif use == "sklearn":
        from ._optional import require

        MiniBatchKMeans = require("sklearn.cluster", "reduced", "k-means without FAISS").MiniBatchKMeans

        km = MiniBatchKMeans(
            n_clusters=int(k), random_state=seed, n_init=3, max_iter=niter * 4, batch_size=2048
        )
        assign = km.fit_predict(x).astype(np.int64)
        cent = np.asarray(km.cluster_centers_, np.float32)
    else:
        raise ConfigError(f"backend must be 'auto', 'faiss' or 'sklearn', got {backend!r}")
    sizes = np.bincount(assign, minlength=k).astype(np.int64)
    if space == "trajectory":
        xy = cent.reshape(k, traj.shape[1], 2)
        centres = np.concatenate([xy, derive_heading(xy)[..., None]], -1).astype(np.float32)
    else:  # the member nearest each centroid (a real trajectory stands for the centre)
        centres = np.empty((k, *traj.shape[1:]), np.float32)
        for c in range(k):
            members = np.flatnonzero(assign == c)
            if len(members) == 0:
                members = np.arange(n)
            centres[c] = traj[members[np.argmax(x[members] @ cent[c])]]
    return Vocabulary(centres=centres, sizes=sizes, assign=assign, backend=use)


@dataclass(frozen=True)
class Augmented:
    """New trajectories ``(M, T, 3)`` with provenance: ``source (M,)`` input row, ``transform
    (M,)`` name and ``parameter (M,)`` value (speed factor, lateral metres, heading radians)."""

    trajectories: np.ndarray
    source: np.ndarray
    transform: np.ndarray
    parameter: np.ndarray


def _speed_scale(traj: np.ndarray, factor: float, dt: float = 0.5) -> np.ndarray:
    """The same path driven ``factor`` times as fast: pose(t) = original(factor·t); beyond the
    recorded 4 s the last step's velocity is held."""
    n, t = traj.shape[:2]
    times = dt * np.arange(0, t + 1)
    src = np.concatenate([np.zeros((n, 1, 3)), traj], 1)
    ext_v = (src[:, -1] - src[:, -2])[:, None]
    want = factor * times[1:]
    out = np.empty_like(traj, dtype=np.float64)
    for c in range(3):
        inside = np.array([np.interp(want, times, src[i, :, c]) for i in range(n)])
        beyond = src[:, -1:, c] + ext_v[..., c] * (want - times[-1])[None] / dt
        out[..., c] = np.where(want[None] <= times[-1], inside, beyond)
    return out


def _lateral_blend(traj: np.ndarray, offset: float) -> np.ndarray:
    """A lane-change blend: y shifted by ``offset`` metres along a smoothstep over the 4 s."""
    t = np.linspace(1 / traj.shape[1], 1.0, traj.shape[1])
    ramp = t * t * (3 - 2 * t)
    out = traj.astype(np.float64).copy()
    out[..., 1] += offset * ramp
    xy = out[..., :2]
    out[..., 2] = derive_heading(xy)
    return out


def _rotate(traj: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = traj.astype(np.float64).copy()
    x, y = traj[..., 0], traj[..., 1]
    out[..., 0], out[..., 1] = c * x - s * y, s * x + c * y
    out[..., 2] = traj[..., 2] + angle
    return out


def within_bounds(
    trajectories: np.ndarray, bounds: ComfortBounds = COMFORT, max_curvature: float = 0.2, tol: float = 0.0
) -> np.ndarray:
    """``(N,)`` bool: every 0.5 s finite-difference step respects the comfort bounds and the
    curvature |yaw rate / speed| stays under ``max_curvature`` 1/m (a 5 m radius) while moving."""
    kin = from_poses(trajectories, dt=0.5)
    ok = kin.within(bounds, tol=tol)
    moving = kin.speed > 1.0
    curv = np.where(moving, np.abs(kin.yaw_rate) / np.maximum(kin.speed, 1e-6), 0.0)
    return ok & (curv <= max_curvature).all(1)


def augment(
    trajectories: object,
    *,
    speed_factors: tuple[float, ...] = (0.85, 1.15),
    lateral_offsets: tuple[float, ...] = (-1.75, 1.75),
    heading_changes: tuple[float, ...] = (-0.05, 0.05),
    bounds: ComfortBounds = COMFORT,
    max_curvature: float = 0.2,
) -> Augmented:
    """New trajectories from recorded ones by speed scaling, lateral lane-change blends and small
    heading changes; each is kept only inside the comfort and curvature bounds."""
    traj = as_trajectories(trajectories)
    parts, src, names, params = [], [], [], []
    rows = np.arange(len(traj))
    for name, values, fn in (
        ("speed_scale", speed_factors, _speed_scale),
        ("lateral_blend", lateral_offsets, _lateral_blend),
        ("heading_change", heading_changes, _rotate),
    ):
        for v in values:
            new = fn(traj, float(v)).astype(np.float32)
            ok = np.isfinite(new).all((1, 2)) & within_bounds(new, bounds, max_curvature)
            parts.append(new[ok])
            src.append(rows[ok])
            names.append(np.full(int(ok.sum()), name))
            params.append(np.full(int(ok.sum()), float(v)))
    return Augmented(
        trajectories=np.concatenate(parts) if parts else np.empty((0, *traj.shape[1:]), np.float32),
        source=np.concatenate(src).astype(np.int64),
        transform=np.concatenate(names).astype(str),
        parameter=np.concatenate(params),
    )
