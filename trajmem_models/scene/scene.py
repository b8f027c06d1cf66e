"""Scenes described by agent tracks and road geometry (the schema of
``scenes_nuscenes_mini/``, docs/data.md): world frame, 10 Hz, metres and radians.

The drivable area is the union of the lane polygons and of the closed road-boundary rings
(ids ``boundary_N``), built once per scene with shapely. Logged poses are box centres; the ego
is NAVSIM's vehicle (nuPlan's Pacifica, :mod:`.vehicle`) and trajmem's ego frame is its rear
axle, 1.461 m behind the box centre along the heading (docs/conventions.md, NAVSIM's convention), so
:meth:`Scene.window` returns rear-axle trajectories and candidates are read in that frame.

What both evaluators read of a scene (so they score the same inputs): the map as NAVSIM layers
(:meth:`Scene.map_layers`: every lane polygon as a ``LANE`` and as a ``ROADBLOCK``, every
closed road boundary as a ``DRIVABLE_AREA``, the drivable area that no lane polygon covers and
that is wider than 2 m as ``INTERSECTION``; the data has no crosswalks or traffic lights), the
route (:meth:`Scene.route_lanes`: the lanes the logged ego centre passes through from ``t``
on), the route centre line (:meth:`Scene.centerline`: the logged ego centre path from ``t``,
extended 50 m straight ahead), and the logged ego states at the rear axle
(:meth:`Scene.ego_states`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely

from trajmem.data import Recording
from trajmem.errors import ConfigError, DataFileError, ShapeError

from .vehicle import PACIFICA

HZ = 10
STATIC_TYPES = ("TRAFFIC_CONE", "TRAFFIC_BARRIER")
AGENT_TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")  # nuPlan's AGENT_TYPES (vehicle, pedestrian, bicycle)
STEER_MIN_SPEED = 0.5  # m/s: below it the steering angle is not inferred from the yaw rate
MAP_RADIUS = 100.0  # map polygons nearer than this to the ego centre are scored (m)


def points_in(polygons: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(point index, polygon index)`` pairs of the points ``xy (P, 2)`` strictly inside the
    ``polygons`` (shapely's ``contains``, the boundary excluded, as NAVSIM tests points):
    bounding boxes through an STRtree, then prepared ``contains_xy`` on those pairs."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(polygons) == 0 or len(xy) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pi, gi = shapely.STRtree(polygons).query(shapely.points(xy))
    ok = shapely.contains_xy(polygons[gi], xy[pi, 0], xy[pi, 1])
    return pi[ok], gi[ok]


def _split(points: np.ndarray, offsets: np.ndarray, what: str = "polylines") -> list[np.ndarray]:
    """The polylines of packed ``points (P, 2)`` at ``offsets (L+1,)``: 0 first, non-decreasing,
    ``P`` last (anything else is a :class:`DataFileError` naming ``what``)."""
    points, offsets = np.asarray(points), np.asarray(offsets)
    if points.ndim != 2 or points.shape[1] != 2:
        raise DataFileError(f"{what}: points must be (P, 2), got {points.shape}")
    if offsets.ndim != 1 or offsets.dtype.kind not in "iu" or len(offsets) < 1:
        raise DataFileError(
            f"{what}: offsets must be a 1-D integer array, got {offsets.shape} {offsets.dtype}"
        )
    if offsets[0] != 0 or offsets[-1] != len(points) or (np.diff(offsets) < 0).any():
        raise DataFileError(
            f"{what}: offsets must rise from 0 to the {len(points)} points without decreasing, "
            f"got {offsets[:3].tolist()}…{offsets[-2:].tolist()}"
        )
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
    lane_ids: list[str] | None = None
    meta: dict | None = None  # where the scene came from (a simulator's environment, config, seed)
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.ego.ndim != 2 or self.ego.shape[1] != 7:
            raise ShapeError(f"scene {self.name}: ego must be (T, 7), got {self.ego.shape}")
        if self.agents.ndim != 3 or self.agents.shape[1:] != self.ego.shape:
            raise ShapeError(
                f"scene {self.name}: agents must be (A, {len(self.ego)}, 7), got {self.agents.shape}"
            )
        ts = np.asarray(self.ts, np.float64)
        if ts.shape != (len(self.ego),):
            raise ShapeError(f"scene {self.name}: ts must be ({len(self.ego)},), got {ts.shape}")
        steps = np.diff(ts)
        if len(steps) and not np.allclose(steps, 1.0 / HZ, atol=1e-3, rtol=0):
            bad = steps[np.argmax(np.abs(steps - 1.0 / HZ))]
            raise ConfigError(
                f"scene {self.name!r}: ts must be seconds at {HZ} Hz (steps of {1.0 / HZ:g} s), found a "
                f"step of {bad!r}"
            )
        a = len(self.agents)
        if np.shape(self.agent_type) != (a,):
            raise ShapeError(
                f"scene {self.name!r}: agent_type must be ({a},) like agents, got {np.shape(self.agent_type)}"
            )
        if len(self.lane_polygons) != len(self.lanes):
            raise ShapeError(
                f"scene {self.name!r}: {len(self.lanes)} lanes and {len(self.lane_polygons)} lane polygons "
                "must align (a (0, 2) polygon where a lane has none)"
            )
        if self.lane_ids is not None and len(self.lane_ids) != len(self.lanes):
            raise ShapeError(
                f"scene {self.name!r}: {len(self.lane_ids)} lane ids for {len(self.lanes)} lanes"
            )
        for kind, group in (
            ("lane", self.lanes),
            ("lane polygon", self.lane_polygons),
            ("boundary", self.boundaries),
        ):
            for i, pts in enumerate(group):
                arr = np.asarray(pts)
                if arr.ndim != 2 or arr.shape[1] != 2 or (arr.size and not np.isfinite(arr).all()):
                    raise ShapeError(
                        f"scene {self.name!r}: {kind} {i} must be finite (P, 2) points, got shape {arr.shape}"
                        + (" with NaN or infinite vertices" if arr.ndim == 2 and arr.size else "")
                    )
        for name, arr in (("ego", self.ego), ("agents", self.agents)):
            if np.isinf(np.asarray(arr, np.float64)).any():
                raise ShapeError(f"scene {self.name!r}: {name} holds infinite values (NaN marks unobserved)")
        if not any(len(p) >= 3 for p in self.lane_polygons) and not any(len(b) >= 3 for b in self.boundaries):
            raise ConfigError(
                f"scene {self.name!r} has no road geometry (no lane polygon, no road boundary): its "
                "drivable area, and so DAC, cannot be computed"
            )

    @classmethod
    def from_recording(cls, rec: Recording) -> Scene:
        """The scene of a :class:`trajmem.data.Recording` (ScenarioNet, Argoverse 2, …). The ego
        poses become box centres: a recording whose ego pose is the rear axle
        (``meta["ego_reference"] == "rear_axle"``, Argoverse 2) is moved forward by the vehicle's
        rear-axle-to-centre distance along its heading. The recording's meta is kept."""
        ego = np.array(rec.ego, np.float64)
        if (rec.meta or {}).get("ego_reference") == "rear_axle":
            d = PACIFICA.rear_axle_to_center
            ego[:, 0] += d * np.cos(ego[:, 2])
            ego[:, 1] += d * np.sin(ego[:, 2])
        return cls(
            name=rec.name,
            ts=np.asarray(rec.ts, np.float64),
            ego=ego,
            agents=np.asarray(rec.agents, np.float64),
            agent_type=np.asarray(rec.agent_type).astype(str),
            lanes=list(rec.lanes),
            lane_polygons=list(rec.lane_polygons),
            boundaries=list(rec.boundaries),
            map_name=rec.map_name,
            lane_ids=list(rec.lane_ids),
            meta={"source": rec.source, **(rec.meta or {})},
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
        """World ``(..., 2)`` points in the ego frame of time index ``t`` (its rear axle)."""
        x0, y0, h0 = self.rear_axle[t]
        c, s = np.cos(h0), np.sin(h0)
        d = np.asarray(xy, np.float64) - (x0, y0)
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)

    def to_world(self, t: int, poses: np.ndarray) -> np.ndarray:
        """Ego-frame ``(..., 3)`` poses of time index ``t`` (rear axle) in the world frame."""
        x0, y0, h0 = self.rear_axle[t]
        c, s = np.cos(h0), np.sin(h0)
        p = np.asarray(poses, np.float64)
        x = x0 + c * p[..., 0] - s * p[..., 1]
        y = y0 + s * p[..., 0] + c * p[..., 1]
        return np.stack([x, y, p[..., 2] + h0], axis=-1)

    # -- the ego at the rear axle -------------------------------------------------------------
    @cached_property
    def rear_axle(self) -> np.ndarray:
        """``(T, 3)`` world rear-axle poses of the logged ego."""
        x, y, h = self.ego[:, 0], self.ego[:, 1], self.ego[:, 2]
        d = PACIFICA.rear_axle_to_center
        return np.stack([x - d * np.cos(h), y - d * np.sin(h), h], axis=1)

    @cached_property
    def ego_states(self) -> np.ndarray:
        """``(T, 11)`` logged ego states at the rear axle, world pose and body-frame
        kinematics (:data:`.tracker.STATE`): speed along the heading, its derivative,
        centripetal lateral acceleration, yaw rate and its derivative (Savitzky–Golay, window 7,
        order 2, on the 10 Hz log), and the steering angle of the kinematic bicycle that turns at
        that yaw rate, ``atan(wheelbase · yaw rate / speed)`` (0 below 0.5 m/s, where the yaw
        rate does not tell it). nuPlan's logged states carry a steering angle of 0; a tracker
        started from 0 in a curve first drives straight and lags it (the logged driver then
        left the drivable area at 13 % of roundabout times, and 3 % at intersections, of
        highway-env scenes: ``benchmarks/bench_logged_driver.py``)."""
        from scipy.signal import savgol_filter

        ok = np.isfinite(self.ego[:, :5]).all(1)
        ego = self.ego.copy()
        if not ok.all():  # gaps: interpolate so derivatives stay finite (eligible times have none)
            idx = np.arange(len(ego))
            for c in range(5):
                ego[:, c] = np.interp(idx, idx[ok], ego[ok, c]) if ok.any() else 0.0
        h = np.unwrap(ego[:, 2])
        v = ego[:, 3] * np.cos(ego[:, 2]) + ego[:, 4] * np.sin(ego[:, 2])
        win = min(7, len(ego) - (1 - len(ego) % 2))
        kw = dict(window_length=win, polyorder=min(2, win - 1), delta=1.0 / HZ, mode="interp")
        yaw = savgol_filter(h, deriv=1, **kw)
        out = np.zeros((len(ego), 11))
        out[:, :3] = self.rear_axle
        out[:, 3] = v
        out[:, 5] = savgol_filter(v, deriv=1, **kw)
        out[:, 6] = v * yaw
        out[:, 9] = yaw
        out[:, 10] = savgol_filter(h, deriv=2, **kw)
        moving = v > STEER_MIN_SPEED
        steer = np.arctan(PACIFICA.wheel_base * yaw / np.where(moving, v, 1.0))
        out[:, 7] = np.where(moving, np.clip(steer, -PACIFICA.max_steering, PACIFICA.max_steering), 0.0)
        return out

    def local_state(self, t: int) -> np.ndarray:
        """The ego state ``(11,)`` at ``t`` in its own rear-axle frame (pose at the origin)."""
        s = self.ego_states[t].copy()
        s[:3] = 0.0
        return s

    # -- map and route, as both evaluators read them -----------------------------------------
    @cached_property
    def _polygons(self) -> tuple[list[str], list[str], np.ndarray]:
        tokens, layers, geoms = [], [], []
        ids = self.lane_ids or [f"lane_{i}" for i in range(len(self.lane_polygons))]
        for lid, p in zip(ids, self.lane_polygons):
            if len(p) >= 3:
                g = shapely.make_valid(shapely.Polygon(p))
                tokens += [str(lid), f"roadblock_{lid}"]
                layers += ["LANE", "ROADBLOCK"]
                geoms += [g, g]
        rings = [shapely.make_valid(shapely.Polygon(b)) for b in self.boundaries if len(b) >= 3]
        for i, g in enumerate(rings):
            tokens.append(f"boundary_{i}")
            layers.append("DRIVABLE_AREA")
            geoms.append(g)
        lanes = [g for g, layer in zip(geoms, layers) if layer == "LANE"]
        if rings and lanes:
            # the drivable area no lane covers, wider than 2 m: intersections (the data has no
            # polygons for the lane connectors that cross them, nor an intersection layer)
            free = shapely.difference(shapely.union_all(rings), shapely.union_all(lanes))
            free = shapely.buffer(shapely.buffer(free, -1.0), 1.0)
            for i, g in enumerate(p for p in shapely.get_parts(free) if p.area > 4.0):
                tokens.append(f"intersection_{i}")
                layers.append("INTERSECTION")
                geoms.append(g)
        geoms = np.array(geoms, dtype=object)  # type: ignore[assignment]
        shapely.prepare(geoms)
        return tokens, layers, geoms  # type: ignore[return-value]

    def map_layers(self, t: int, radius: float = MAP_RADIUS) -> tuple[list[str], list[str], np.ndarray]:
        """``(tokens, layer names, polygons)`` of the map within ``radius`` m of the ego centre at
        ``t``: lanes as ``LANE`` and ``ROADBLOCK``, closed road boundaries as ``DRIVABLE_AREA``,
        the drivable area no lane covers (wider than 2 m) as ``INTERSECTION``."""
        tokens, layers, geoms = self._polygons
        near = shapely.dwithin(geoms, shapely.Point(*self.ego[t, :2]), radius)
        return (
            [tokens[i] for i in np.flatnonzero(near)],
            [layers[i] for i in np.flatnonzero(near)],
            geoms[near],
        )

    def near_agents(self, t: int, radius: float = MAP_RADIUS, steps: int = 41) -> np.ndarray:
        """Indices of the agents observed within ``radius`` m of the ego centre at ``t`` at some
        step of ``t … t + steps − 1`` (the tracks both evaluators score against)."""
        key = ("near", t, radius, steps)
        if key not in self._cache:
            ag = self.agents[:, t : t + steps, :2]
            d = np.hypot(ag[..., 0] - self.ego[t, 0], ag[..., 1] - self.ego[t, 1])
            self._cache[key] = np.flatnonzero(np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1) < radius)
        return self._cache[key]

    def route_lanes(self, t: int) -> list[str]:
        """Tokens of the lanes whose polygon holds the logged ego centre at some time from ``t``
        on (the route; NAVSIM's comes from the route roadblocks of its map)."""
        tokens, layers, geoms = self._polygons
        lanes = np.array([i for i, layer in enumerate(layers) if layer == "LANE"], dtype=np.int64)
        path = self.ego[t:, :2]
        path = path[np.isfinite(path).all(1)]
        if len(lanes) == 0 or len(path) == 0:
            return []
        _, hit = points_in(geoms[lanes], path)
        return [tokens[i] for i in lanes[np.unique(hit)]]

    def centerline(self, t: int) -> np.ndarray:
        """``(P, 3)`` route centre line ``x, y, heading``: the logged ego centre path from ``t``
        (points closer than 5 cm dropped), extended 50 m straight ahead."""
        path = self.ego[t:, :3]
        path = path[np.isfinite(path).all(1)]
        if not len(path):
            raise ConfigError(f"scene {self.name!r}: the ego is not observed at or after step {t}: no route")
        keep = np.ones(len(path), bool)
        last = 0
        for i in range(1, len(path)):  # drop points within 5 cm of the last kept one
            keep[i] = np.linalg.norm(path[i, :2] - path[last, :2]) > 0.05
            last = i if keep[i] else last
        path = path[keep]
        h = self.ego[t, 2] if len(path) < 2 else float(np.arctan2(*(path[-1, 1::-1] - path[-2, 1::-1])))
        end = path[-1, :2] + 50.0 * np.array([np.cos(h), np.sin(h)])
        out = np.concatenate([path[:, :2], end[None]])
        head = np.concatenate([np.arctan2(np.diff(out[:, 1]), np.diff(out[:, 0])), [h]])
        return np.column_stack([out, np.unwrap(head)])

    def window(self, t: int) -> tuple[np.ndarray, np.ndarray, float]:
        """``(history (4, 3), future (8, 3), speed)`` in the rear-axle ego frame of ``t``
        (docs/conventions.md: history at t−1.5 … t, future at t+0.5 … t+4.0)."""
        h0 = self.rear_axle[t, 2]

        def poses(idx):
            xy = self.to_ego(t, self.rear_axle[idx, :2])
            head = np.unwrap(self.ego[idx, 2] - h0)
            return np.concatenate([xy, head[:, None]], axis=1).astype(np.float32)

        hist = poses(np.array([t - 15, t - 10, t - 5, t]))
        hist[-1] = 0.0
        fut = poses(t + 5 * np.arange(1, 9))
        fut[:, 2] = np.unwrap(np.concatenate([[0.0], fut[:, 2]]))[1:]
        return hist, fut, float(np.hypot(*self.ego[t, 3:5]))


def load_scene(path: str | Path) -> Scene:
    """Read one ``scene-XXXX.npz`` (no pickle). A missing, damaged or foreign file, or one whose
    arrays do not fit together, is a :class:`DataFileError` naming the file."""
    path = Path(path)
    if not path.exists():
        raise DataFileError(f"no scene file at {str(path)!r}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        rl_ids = [str(s) for s in arrays["road_line_id"]]
        rings = _split(arrays["road_lines"], arrays["road_line_offsets"], f"{str(path)!r}: road lines")
        if len(rl_ids) != len(rings):
            raise DataFileError(f"{str(path)!r}: {len(rl_ids)} road line ids for {len(rings)} road lines")
        return Scene(
            name=str(arrays["scene"]),
            ts=np.asarray(arrays["ts"], np.float64),
            ego=np.asarray(arrays["ego"], np.float64),
            agents=np.asarray(arrays["agents"], np.float64),
            agent_type=np.asarray(arrays["agent_type"]).astype(str),
            lanes=_split(arrays["lanes"], arrays["lane_offsets"], f"{str(path)!r}: lanes"),
            lane_polygons=_split(
                arrays["lane_polygons"], arrays["lane_polygon_offsets"], f"{str(path)!r}: lane polygons"
            ),
            boundaries=[r for r, i in zip(rings, rl_ids) if i.startswith("boundary_")],
            map_name=str(arrays["map_name"]),
            lane_ids=[str(i) for i in arrays["lane_id"]] if "lane_id" in arrays else None,
            meta=json.loads(str(arrays["meta_json"])) if "meta_json" in arrays else None,
        )
    except DataFileError:
        raise
    except KeyError as exc:
        raise DataFileError(
            f"{str(path)!r} is not a scene file of the expected schema (missing {exc})"
        ) from None
    except Exception as exc:  # damaged zip, bad JSON, arrays that do not fit: named, never raw
        raise DataFileError(
            f"{str(path)!r} is not a readable scene file ({type(exc).__name__}: {exc})"
        ) from None


def save_scene(scene: Scene, path: str | Path) -> Path:
    """Write ``scene`` as a ``scene-XXXX.npz`` of the schema :func:`load_scene` reads (no
    pickle; atomically; missing folders are made). Road boundaries are stored as road lines
    ``boundary_N``."""
    from trajmem.storage import atomic

    def packed(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        offsets = np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int64)
        flat = (
            np.concatenate([np.asarray(a, np.float64).reshape(-1, 2) for a in arrays])
            if arrays
            else np.zeros((0, 2))
        )
        return flat, offsets

    lanes, lane_off = packed(scene.lanes)
    polys, poly_off = packed(scene.lane_polygons)
    rings, ring_off = packed(scene.boundaries)
    arrays = {
        "scene": np.array(scene.name),
        "ts": np.asarray(scene.ts),
        "ego": np.asarray(scene.ego, np.float64),
        "agents": np.asarray(scene.agents, np.float64),
        "agent_type": np.asarray(scene.agent_type).astype(str),
        "lanes": lanes,
        "lane_offsets": lane_off,
        "lane_polygons": polys,
        "lane_polygon_offsets": poly_off,
        "road_lines": rings,
        "road_line_offsets": ring_off,
        "road_line_id": np.array([f"boundary_{i}" for i in range(len(scene.boundaries))], dtype=str),
        "map_name": np.array(scene.map_name),
        "lane_id": np.array(scene.lane_ids or [f"lane_{i}" for i in range(len(scene.lanes))], dtype=str),
        "meta_json": np.array(json.dumps(scene.meta or {}, sort_keys=True)),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]

    atomic.write_file(path, write)
    return path


def scenes_from_scenarionet(path: str | Path, *, progress: bool = True) -> list[Scene]:
    """The scenes of a ScenarioNet ``.pkl`` or directory (:func:`trajmem.data.read_scenarionet`,
    read through its restricted unpickler)."""
    from trajmem.data import read_scenarionet

    return [Scene.from_recording(r) for r in read_scenarionet(path, progress=progress)]


def scene_from_av2(parquet: str | Path, map_json: str | Path | None = None) -> Scene:
    """The scene of one Argoverse 2 motion-forecasting scenario (:func:`trajmem.data.read_av2_scenario`)."""
    from trajmem.data import read_av2_scenario

    return Scene.from_recording(read_av2_scenario(parquet, map_json))


def load_scenes(directory: str | Path) -> list[Scene]:
    """Every ``scene-*.npz`` of a directory (sorted by name)."""
    files = sorted(Path(directory).glob("scene-*.npz"))
    if not files:
        raise ConfigError(f"no scene-*.npz files in {str(directory)!r}")
    return [load_scene(f) for f in files]
