"""Geometric inputs of a scorer (``ScorerConfig(geometry=True)``): per candidate, how its path
meets the constant-velocity forecasts of the live agents and the drivable area — what
PDM-Closed checks its proposals against, handed to a learned scorer as features.

Beyond the paper: its scorer sees the candidates and scene tokens only. Every candidate ``(8,
3)`` (0.5 s rear-axle poses in the ego frame, docs/conventions.md) is interpolated to 10 Hz as
both evaluators interpolate it before tracking (:func:`~trajmem_models.dynamics.tracker.reference`),
not tracked: tracking 300 candidates takes ~0.25 s on one core, the interpolation ~1 ms, and the
tracker's lag behind the poses is what the gate's kinematic features describe. Then
:data:`GEOMETRY_FEATURES`, each in ``[-0.2, 1]``:

- ``collides``: 1 if the path touches an agent's forecast within 4 s (:func:`.safety.contact`);
- ``contact_urgency``: ``1 − t / 4 s`` of the first contact (0 without one);
- ``clearance``: the smallest centre distance to an agent less both bounding radii, clipped to
  ``[−2, 10]`` m, divided by 10 (1 without agents);
- ``off_area_share``: the share of 0.2 s steps at which a corner of the ego's footprint lies
  outside the drivable area (0 for a scene without one);
- ``off_area_urgency``: ``1 − t / 4 s`` of the first such step (0 without one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from trajmem.errors import ConfigError, ShapeError

from ..dynamics.tracker import DT, reference
from ..safety import contact, scene_agents
from ..scene.vehicle import PACIFICA

GEOMETRY_FEATURES = ("collides", "contact_urgency", "clearance", "off_area_share", "off_area_urgency")
HORIZON_S = 4.0
#: every how many tracker steps (0.1 s) the footprint is tested against the drivable area
AREA_EVERY = 2


@dataclass(frozen=True)
class SceneGeometry:
    """One scene time: the live agents ``agents (A, 7)`` in the ego's rear-axle frame
    (:func:`.safety.scene_agents`), the drivable area (world frame, or ``None``) and the ego's
    world rear-axle pose ``origin (3,)`` (x, y m; heading rad)."""

    agents: np.ndarray
    drivable: Any
    origin: np.ndarray

    @classmethod
    def of(cls, scene: Any, t: int) -> SceneGeometry:
        """The geometry of ``scene`` (a :class:`~trajmem_models.scene.Scene`) at time index ``t``."""
        area = scene.drivable_area if len(scene.lane_polygons) or len(scene.boundaries) else None
        return cls(
            agents=scene_agents(scene, int(t)),
            drivable=area,
            origin=np.asarray(scene.rear_axle[int(t)], np.float64),
        )


def candidate_geometry(candidates: np.ndarray, g: SceneGeometry) -> np.ndarray:
    """``(K, len(GEOMETRY_FEATURES))`` float32 features (module docstring) of ``candidates (K,
    8, 3)`` in the scene time ``g``."""
    cand = np.asarray(candidates, np.float64)
    if cand.ndim != 3 or cand.shape[1:] != (8, 3):
        raise ShapeError(f"candidates must be (K, 8, 3), got {cand.shape}")
    if not np.isfinite(cand).all():
        raise ConfigError("candidates must be finite")
    out = np.zeros((len(cand), len(GEOMETRY_FEATURES)), np.float32)
    if len(cand) == 0:
        return out
    states = reference(cand)  # (K, 41, 3) at 10 Hz from the origin
    first, clear = contact(states, g.agents, HORIZON_S)
    hit = np.isfinite(first)
    out[:, 0] = hit
    out[:, 1] = np.where(hit, 1.0 - np.where(hit, first, 0.0) / HORIZON_S, 0.0)
    out[:, 2] = np.clip(np.where(np.isfinite(clear), clear, 10.0), -2.0, 10.0) / 10.0
    if g.drivable is not None:
        steps = min(states.shape[1], int(round(HORIZON_S / DT)) + 1)
        s = states[:, 1:steps:AREA_EVERY]
        off = _off_area(s, g.drivable, g.origin)  # (K, S')
        out[:, 3] = off.mean(1)
        t_off = (1 + AREA_EVERY * np.argmax(off, axis=1)) * DT
        out[:, 4] = np.where(off.any(1), 1.0 - t_off / HORIZON_S, 0.0)
    return out


def _off_area(states: np.ndarray, area: Any, origin: np.ndarray) -> np.ndarray:
    """``(K, S)`` bool: a corner of the footprint at rear-axle states ``(K, S, ≥3)`` (ego frame)
    lies outside ``area`` (world frame; ``origin``: the ego frame's world pose)."""
    v = PACIFICA
    h = states[..., 2]
    c, s = np.cos(h), np.sin(h)
    # corners relative to the rear axle: front/rear along the heading, left/right across it
    along = np.array([v.front_length, v.front_length, -v.rear_length, -v.rear_length])
    across = np.array([v.half_width, -v.half_width, v.half_width, -v.half_width])
    x = states[..., 0, None] + c[..., None] * along - s[..., None] * across
    y = states[..., 1, None] + s[..., None] * along + c[..., None] * across
    x0, y0, h0 = origin
    c0, s0 = np.cos(h0), np.sin(h0)
    wx, wy = x0 + c0 * x - s0 * y, y0 + s0 * x + c0 * y
    inside = shapely.contains_xy(area, wx.ravel(), wy.ravel()).reshape(wx.shape)
    return ~inside.all(-1)


@dataclass
class GeometryContext:
    """Per scene of a batch its :class:`SceneGeometry`; :meth:`features` computes the features of
    a batch of candidates, each candidate once (remembered by its poses: a planner scoring the
    top-300 and then its top-50 in the same context pays for 300)."""

    scenes: Sequence[SceneGeometry]
    _memo: list[dict[bytes, np.ndarray]] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self.scenes = list(self.scenes)
        self._memo = [{} for _ in self.scenes]

    @classmethod
    def of(cls, scene: Any, times: Sequence[int] | np.ndarray) -> GeometryContext:
        """The geometry of ``scene`` at each time index of ``times`` (one batch row each)."""
        return cls([SceneGeometry.of(scene, int(t)) for t in np.asarray(times).ravel()])

    def features(self, trajectories: np.ndarray) -> np.ndarray:
        """``(B, K, len(GEOMETRY_FEATURES))`` float32 of candidates ``(B, K, 8, 3)``, B the
        number of scenes of this context."""
        traj = np.ascontiguousarray(np.asarray(trajectories, np.float32))
        if traj.ndim != 4 or traj.shape[0] != len(self.scenes) or traj.shape[2:] != (8, 3):
            raise ShapeError(
                f"candidates must be (B, K, 8, 3) with B = {len(self.scenes)} scenes, got {traj.shape}"
            )
        out = np.zeros((*traj.shape[:2], len(GEOMETRY_FEATURES)), np.float32)
        for b, (g, memo) in enumerate(zip(self.scenes, self._memo)):
            keys = [traj[b, k].tobytes() for k in range(traj.shape[1])]
            todo = [k for k, key in enumerate(keys) if key not in memo]
            if todo:
                for k, f in zip(todo, candidate_geometry(traj[b, todo], g)):
                    memo[keys[k]] = f
            if keys:
                out[b] = np.stack([memo[key] for key in keys])
        return out
