"""Scenes described by agent tracks and road geometry (the schema of
``../shared/data/scenes_nuscenes_mini/``): world frame, 10 Hz, metres and radians.

The drivable area is the union of the lane polygons and of the closed road-boundary rings
(ids ``boundary_N``), built once per scene with shapely. Poses are box centres (the data has no
rear-axle offset); trajmem's ego frame is taken at the ego box centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely

from trajmem.errors import ConfigError, ShapeError

HZ = 10
STATIC_TYPES = ("TRAFFIC_CONE", "TRAFFIC_BARRIER")


def _split(points: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    return [points[offsets[i] : offsets[i + 1]] for i in range(len(offsets) - 1)]


@dataclass
class Scene:
    """``ego (T, 7)`` and ``agents (A, T, 7)`` as ``[x, y, heading, vx, vy, length, width]``
    (NaN where unobserved), ``agent_type (A,)``, lane centre lines (driving direction = point
    order), lane polygons and road-boundary rings (lists of ``(P, 2)`` arrays)."""

    name: str
    ts: np.ndarray
    ego: np.ndarray
    agents: np.ndarray
    agent_type: np.ndarray
    lanes: list[np.ndarray]
    lane_polygons: list[np.ndarray]
    boundaries: list[np.ndarray]
    map_name: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.ego.ndim != 2 or self.ego.shape[1] != 7:
            raise ShapeError(f"scene {self.name}: ego must be (T, 7), got {self.ego.shape}")
        if self.agents.ndim != 3 or self.agents.shape[1:] != self.ego.shape:
            raise ShapeError(
                f"scene {self.name}: agents must be (A, {len(self.ego)}, 7), got {self.agents.shape}"
            )
        if not any(len(p) >= 3 for p in self.lane_polygons) and not any(len(b) >= 3 for b in self.boundaries):
            raise ConfigError(
                f"scene {self.name!r} has no road geometry (no lane polygon, no road boundary): its "
                "drivable area, and so DAC, cannot be computed"
            )

    @property
    def n_steps(self) -> int:
        return len(self.ego)

    @cached_property
    def drivable_area(self) -> shapely.Geometry:
        polys = [shapely.Polygon(p) for p in self.lane_polygons if len(p) >= 3]
        polys += [shapely.Polygon(b) for b in self.boundaries if len(b) >= 3]
        area = shapely.union_all([shapely.make_valid(p) for p in polys])
        shapely.prepare(area)
        return area

    @cached_property
    def lane_lines(self) -> np.ndarray:
        lines = np.array([shapely.LineString(c) for c in self.lanes if len(c) >= 2], dtype=object)
        return lines

    @cached_property
    def lane_tree(self) -> shapely.STRtree:
        return shapely.STRtree(self.lane_lines)

    def eligible_times(self, history_s: float = 2.0, future_s: float = 4.0) -> np.ndarray:
        """Time indices with ``history_s`` of ego history and ``future_s`` of future."""
        h, f = int(round(history_s * HZ)), int(round(future_s * HZ))
        idx = np.arange(h, self.n_steps - f)
        ok = np.array([np.isfinite(self.ego[i - h : i + f + 1, :3]).all() for i in idx], dtype=bool)
        return idx[ok]

    def to_ego(self, t: int, xy: np.ndarray) -> np.ndarray:
        """World ``(..., 2)`` points in the ego frame of time index ``t``."""
        x0, y0, h0 = self.ego[t, :3]
        c, s = np.cos(h0), np.sin(h0)
        d = np.asarray(xy, np.float64) - (x0, y0)
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)

    def to_world(self, t: int, poses: np.ndarray) -> np.ndarray:
        """Ego-frame ``(..., 3)`` poses of time index ``t`` in the world frame."""
        x0, y0, h0 = self.ego[t, :3]
        c, s = np.cos(h0), np.sin(h0)
        p = np.asarray(poses, np.float64)
        x = x0 + c * p[..., 0] - s * p[..., 1]
        y = y0 + s * p[..., 0] + c * p[..., 1]
        return np.stack([x, y, p[..., 2] + h0], axis=-1)

    def window(self, t: int) -> tuple[np.ndarray, np.ndarray, float]:
        """``(history (4, 3), future (8, 3), speed)`` in the ego frame of ``t`` (DESIGN.md:
        history at t−1.5 … t, future at t+0.5 … t+4.0)."""
        h0 = self.ego[t, 2]

        def poses(idx):
            xy = self.to_ego(t, self.ego[idx, :2])
            head = np.unwrap(self.ego[idx, 2] - h0)
            return np.concatenate([xy, head[:, None]], axis=1).astype(np.float32)

        hist = poses(np.array([t - 15, t - 10, t - 5, t]))
        hist[-1] = 0.0
        fut = poses(t + 5 * np.arange(1, 9))
        fut[:, 2] = np.unwrap(np.concatenate([[0.0], fut[:, 2]]))[1:]
        return hist, fut, float(np.hypot(*self.ego[t, 3:5]))


def load_scene(path: str | Path) -> Scene:
    """Read one ``scene-XXXX.npz`` (no pickle)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"no scene file at {str(path)!r}")
    z = np.load(path, allow_pickle=False)
    try:
        rl_ids = [str(s) for s in z["road_line_id"]]
        rings = _split(z["road_lines"], z["road_line_offsets"])
        return Scene(
            name=str(z["scene"]),
            ts=z["ts"],
            ego=z["ego"],
            agents=z["agents"],
            agent_type=z["agent_type"],
            lanes=_split(z["lanes"], z["lane_offsets"]),
            lane_polygons=_split(z["lane_polygons"], z["lane_polygon_offsets"]),
            boundaries=[r for r, i in zip(rings, rl_ids) if i.startswith("boundary_")],
            map_name=str(z["map_name"]),
        )
    except KeyError as exc:
        raise ConfigError(
            f"{str(path)!r} is not a scene file of the expected schema (missing {exc})"
        ) from None


def load_scenes(directory: str | Path) -> list[Scene]:
    files = sorted(Path(directory).glob("scene-*.npz"))
    if not files:
        raise ConfigError(f"no scene-*.npz files in {str(directory)!r}")
    return [load_scene(f) for f in files]
