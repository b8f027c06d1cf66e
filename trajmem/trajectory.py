"""Trajectory conventions of docs/conventions.md: shapes, frames and the heading of (N, T, 2) inputs.

A trajectory is float32 ``(T, 3)``: ``x, y, heading`` per future pose in the ego frame at the
current time (metres, x forward, y left, heading in radians counter-clockwise, unwrapped).
Batches are ``(N, T, 3)``.
"""

from __future__ import annotations

import numpy as np

from ._validate import as_float_array, check_finite, check_ndim, check_nonempty
from .errors import ShapeError

#: Number of future poses and their spacing (NAVSIM: 8 poses at 0.5 s, 4 s).
HORIZON = 8
DT = 0.5
#: Below this displacement (metres) the derived heading is held (GPS jitter at standstill).
HEADING_HOLD_DISTANCE = 0.2


def derive_heading(xy: np.ndarray, hold_distance: float = HEADING_HOLD_DISTANCE) -> np.ndarray:
    """Heading of each pose of ``(N, T, 2)`` positions in the ego frame, radians, unwrapped.

    The heading at pose ``i`` is the direction of the chord from pose ``i-1`` to pose ``i+1``
    (the origin stands before pose 0, the last pose uses the backward chord), the central
    difference of the motion. While that chord is shorter than ``hold_distance`` metres the
    previous heading is held (the origin's heading is 0), so jitter at standstill cannot swing
    it. Returns ``(N, T)`` float32.
    """
    xy = np.asarray(xy, dtype=np.float64)
    n, t = xy.shape[:2]
    padded = np.concatenate([np.zeros((n, 1, 2)), xy], axis=1)  # origin first
    heading = np.zeros((n, t))
    prev = np.zeros(n)
    for i in range(t):
        lo = padded[:, i]  # pose i-1 (origin for i = 0)
        hi = padded[:, min(i + 2, t)]  # pose i+1, or pose i at the end
        d = hi - lo
        dist = np.hypot(d[:, 0], d[:, 1])
        raw = np.arctan2(d[:, 1], d[:, 0])
        # unwrap against the previous heading so the result is continuous
        raw = prev + (raw - prev + np.pi) % (2 * np.pi) - np.pi
        cur = np.where(dist >= hold_distance, raw, prev)
        heading[:, i] = cur
        prev = cur
    return heading.astype(np.float32)


def as_trajectories(x: object, name: str = "trajectories", horizon: int | None = None) -> np.ndarray:
    """Validate a batch of trajectories and return it as float32 ``(N, T, 3)``.

    Accepts ``(N, T, 3)`` and ``(N, T, 2)``; the latter gets a heading from
    :func:`derive_heading`. ``horizon`` (if given) is the required ``T``.
    """
    arr = as_float_array(x, name, np.float32)
    check_ndim(arr, (3,), name, "(N, T, 3) or (N, T, 2)")
    if arr.shape[2] not in (2, 3):
        raise ShapeError(f"{name} must have 3 channels (x, y, heading) or 2 (x, y), got shape {arr.shape}")
    if arr.shape[1] == 0:
        raise ShapeError(f"{name} has no poses (shape {arr.shape})")
    if horizon is not None and arr.shape[1] != horizon:
        raise ShapeError(f"{name} must have T = {horizon} poses, got shape {arr.shape}")
    check_nonempty(arr, name)
    check_finite(arr, name)
    if arr.shape[2] == 2:
        heading = derive_heading(arr)
        arr = np.concatenate([arr, heading[..., None]], axis=2)
    return np.ascontiguousarray(arr, dtype=np.float32)


def ade(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Average displacement error (metres) between ``(..., T, ≥2)`` trajectories, over T."""
    return np.linalg.norm(np.asarray(a)[..., :2] - np.asarray(b)[..., :2], axis=-1).mean(-1)


def fde(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Final displacement error (metres) between ``(..., T, ≥2)`` trajectories."""
    return np.linalg.norm(np.asarray(a)[..., -1, :2] - np.asarray(b)[..., -1, :2], axis=-1)


def exact_dedup(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-occurrence rows of distinct trajectories (sorted) and how many each stands for."""
    flat = np.ascontiguousarray(traj.reshape(len(traj), -1) + np.float32(0.0))  # -0.0 -> 0.0
    _, first, inverse, counts = np.unique(
        flat, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    order = np.argsort(first)
    return first[order], counts[order].astype(np.int64)
