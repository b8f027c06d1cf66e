"""Scenes with scale from highway-env (gymnasium; IDM/MOBIL drivers, no downloads).

:func:`simulate_scene` runs one of highway-env's environments (:data:`ENVS`: highway, merge,
roundabout, intersection) with every vehicle driven by highway-env's IDM/MOBIL model (the
controlled vehicle too, replaced by an IDM vehicle of the same state), at 10 Hz for
``duration_s``, and exports it as a trajmem :class:`~trajmem_models.labels.Scene` (the schema of
the nuScenes scenes): agents ``[x, y, heading, vx, vy, length, width]`` at 10 Hz (NaN before a
vehicle enters and after it leaves), lane centre lines in driving direction sampled every metre
near the traffic, lane polygons from the lane widths, and road boundaries (the outlines of the
union of the lanes). One recorded driver that never crashed and stayed for the whole scene is
chosen (seeded) as the ego. The driver model (IDM, aggressive, defensive), traffic density and
vehicle count are drawn from the seed, and recorded with the environment, its configuration
and the seed in the scene's ``meta``.

highway-env's y axis points down its screen; trajmem's world frame is y up (x forward, y left
in the ego frame), so positions and headings are mirrored on export (y → −y, heading →
−heading): right-hand traffic stays right-hand traffic.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from trajmem.errors import ConfigError
from trajmem.util import require

from ..scene.scene import HZ, Scene
from .route import route_command

#: trajmem's names of the environments and highway-env's ids.
ENVS = {
    "highway": "highway-v0",
    "merge": "merge-v0",
    "roundabout": "roundabout-v0",
    "intersection": "intersection-v0",
}
DRIVERS = {
    "idm": "highway_env.vehicle.behavior.IDMVehicle",
    "aggressive": "highway_env.vehicle.behavior.AggressiveVehicle",
    "defensive": "highway_env.vehicle.behavior.DefensiveVehicle",
}
#: Lanes are sampled this far beyond the traffic (m); highway-env's highway lanes are 10 km long.
LANE_MARGIN = 80.0
#: A lane leaving the map goes on straight this far (m) at least, and as far as the traffic goes.
DEAD_END_EXTENSION = 150.0


class UnusableSceneError(ConfigError):
    """highway-env gave no vehicle of a seed's scene that could be the logged ego (every one
    crashed or left the road before the end): that seed has no scene."""


@dataclass(frozen=True)
class SimConfig:
    """What one scene is made of (drawn from its seed by :func:`config_for`)."""

    env: str
    seed: int
    duration_s: float = 20.0
    driver: str = "idm"
    density: float = 1.0
    vehicles: int = 20

    def highway_env_config(self) -> dict[str, Any]:
        cfg: dict[str, Any] = {
            "simulation_frequency": HZ,
            "policy_frequency": HZ,
            "duration": self.duration_s + 5,
            "other_vehicles_type": DRIVERS[self.driver],
            "offroad_terminal": False,
        }
        if self.env == "highway":
            cfg.update(vehicles_count=self.vehicles, vehicles_density=self.density, lanes_count=4)
        return cfg


def config_for(env: str, seed: int, *, duration_s: float = 20.0) -> SimConfig:
    """The seeded variation of scene ``seed`` of ``env``: driver model, density, vehicle count."""
    if env not in ENVS:
        raise ConfigError(f"unknown environment {env!r}: use one of {sorted(ENVS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), sorted(ENVS).index(env)])
    driver = str(rng.choice(sorted(DRIVERS)))
    density = float(np.round(rng.uniform(0.7, 1.6), 2))
    vehicles = int(rng.integers(12, 30))
    return SimConfig(
        env=env, seed=int(seed), duration_s=duration_s, driver=driver, density=density, vehicles=vehicles
    )


#: Version of the export: scenes cached by an older one are made again (2: ``ts`` in seconds,
#: as the nuScenes scenes; version 1 wrote microseconds, which NAVSIM's scorer read as seconds;
#: 3: ``meta["route_command"]``, the ego's route command per step, the rule of closed loop;
#: 4: roundabout drivers keep to the ring's curve speed, :func:`keep_to_curve_speed`; a dead
#: end goes on as far as the traffic goes; exits go on straight, :func:`extend_exits`; 5: every
#: scene as its seed gives it in a fresh process, :func:`reset_driver_classes` — before, a scene
#: made after an intersection scene in the same process had that scene's driver parameters).
EXPORT_VERSION = 5
#: The lateral acceleration (m/s²) roundabout drivers keep to, below NAVSIM's comfort bound of
#: 4.89: highway-env's own drivers take its 20 m ring at 15–17 m/s (10–15 m/s², beyond any
#: car's grip), which no tracker follows (the logged driver failed DAC at 10.6 % of roundabout
#: times, benchmarks/README.md "Does the logged driver pass DAC?").
ROUNDABOUT_LAT_ACC = 4.0


def keep_to_curve_speed(road: Any, lat_acc: float = ROUNDABOUT_LAT_ACC) -> float:
    """Caps every lane's speed limit of ``road`` (which highway-env's IDM drivers keep to) at the
    speed ``√(lat_acc / κ)`` of its sharpest curve (κ the largest curvature of any lane, from
    its heading every metre), and the drivers' speeds and target speeds with it: the approaches
    too, so drivers reach the ring at its speed instead of braking in it. Returns that speed
    (m/s); ``inf`` on a road without curves."""
    kappa = 0.0
    lanes = [lane for ends in road.network.graph.values() for group in ends.values() for lane in group]
    for lane in lanes:
        s = np.arange(0.0, float(lane.length) + 1e-9, 1.0)
        if len(s) > 1:
            h = np.unwrap([lane.heading_at(x) for x in s])
            kappa = max(kappa, float(np.abs(np.diff(h)).max()))
    if kappa <= 0:
        return float("inf")
    v = float(np.sqrt(lat_acc / kappa))
    for lane in lanes:
        lane.speed_limit = v if lane.speed_limit is None else min(float(lane.speed_limit), v)
    for veh in road.vehicles:
        veh.speed = min(float(veh.speed), v)
        if getattr(veh, "target_speed", None) is not None:
            veh.target_speed = min(float(veh.target_speed), v)
    return v


def _gym() -> Any:
    require("highway_env", "sim", "simulated scenes")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    _driver_defaults()
    return gym


#: Per highway-env vehicle class, its own upper-case class attributes (the driver models'
#: parameters) as first seen in this process, before any environment was made.
_DRIVER_DEFAULTS: dict[type, dict[str, Any]] = {}


def _vehicle_classes() -> list[type]:
    from highway_env.vehicle import behavior, controller, kinematics

    mods = (kinematics, controller, behavior)
    found = {
        c for m in mods for c in vars(m).values() if isinstance(c, type) and issubclass(c, kinematics.Vehicle)
    }
    return sorted(found, key=lambda c: f"{c.__module__}.{c.__qualname__}")


def _driver_defaults() -> dict[type, dict[str, Any]]:
    if not _DRIVER_DEFAULTS:
        for cls in _vehicle_classes():
            _DRIVER_DEFAULTS[cls] = {k: v for k, v in vars(cls).items() if k.isupper()}
    return _DRIVER_DEFAULTS


def reset_driver_classes() -> None:
    """Put highway-env's driver models back to their own parameters. highway-env's
    IntersectionEnv writes ``DISTANCE_WANTED``, ``COMFORT_ACC_MAX`` and ``COMFORT_ACC_MIN`` onto
    the class of its other vehicles (``_make_vehicles``) for the rest of the process, so a scene
    (of any environment: every driver here is an ``IDMVehicle``) depended on which scenes the
    process had made before it. :func:`make_environment` calls this first: every scene and
    episode is what its seed gives in a fresh process."""
    for cls, own in _driver_defaults().items():
        for k in [k for k in vars(cls) if k.isupper() and k not in own]:
            delattr(cls, k)
        for k, v in own.items():
            if vars(cls).get(k, object()) is not v:
                setattr(cls, k, v)


def _state(v: Any) -> list[float]:
    x, y = (float(c) for c in v.position)
    vx, vy = (float(c) for c in v.velocity)
    return [x, -y, -float(v.heading), vx, -vy, float(v.LENGTH), float(v.WIDTH)]


def _lanes(road: Any, x_lo: float, x_hi: float, y_lo: float, y_hi: float) -> tuple[list, list]:
    """Centre lines (driving direction) and polygons of every lane, sampled every metre where
    they come within :data:`LANE_MARGIN` of the traffic's bounding box; mirrored to y up. A lane
    that leads nowhere (a road leaving the map) goes on straight for :data:`DEAD_END_EXTENSION`
    or as far as the traffic goes, as highway-env's vehicles do past its end."""
    centres, polys = [], []
    graph = road.network.graph
    for _from, tos in graph.items():
        for _to, lanes in tos.items():
            dead_end = not graph.get(_to)
            for lane in lanes:
                c, p = _sample(lane, dead_end, x_lo, x_hi, y_lo, y_hi)
                if c is not None:
                    centres.append(c)
                    polys.append(p)
    return centres, polys


def _sample(lane: Any, dead_end: bool, x_lo: float, x_hi: float, y_lo: float, y_hi: float) -> tuple:
    length = float(lane.length)
    s = np.arange(0.0, length + 1e-9, 1.0)
    if s[-1] < length:
        s = np.append(s, length)
    end, heading = np.asarray(lane.position(length, 0.0), np.float64), float(lane.heading_at(length))
    # as far as the traffic goes beyond the end (a fast road's traffic drives on past it)
    reach = max(np.hypot(x - end[0], y - end[1]) for x in (x_lo, x_hi) for y in (y_lo, y_hi)) + LANE_MARGIN
    extension = max(DEAD_END_EXTENSION, float(np.ceil(reach)))
    ahead = np.arange(1.0, extension + 1e-9, 1.0) if dead_end else np.zeros(0)

    def position(si: float, lateral: float) -> np.ndarray:
        if si <= length:
            return np.asarray(lane.position(si, lateral), np.float64)
        d = np.array([np.cos(heading), np.sin(heading)])
        return end + (si - length) * d + lateral * np.array([-d[1], d[0]])

    s = np.concatenate([s, length + ahead])
    pts = np.array([position(si, 0.0) for si in s], np.float64)
    near = (
        (pts[:, 0] > x_lo - LANE_MARGIN)
        & (pts[:, 0] < x_hi + LANE_MARGIN)
        & (pts[:, 1] > y_lo - LANE_MARGIN)
        & (pts[:, 1] < y_hi + LANE_MARGIN)
    )
    if near.sum() < 2:
        return None, None
    idx = np.flatnonzero(near)
    s, centre = s[idx[0] : idx[-1] + 1], pts[idx[0] : idx[-1] + 1]
    half = np.array([lane.width_at(min(si, length)) / 2 for si in s])
    left = np.array([position(si, -w) for si, w in zip(s, half)])
    right = np.array([position(si, w) for si, w in zip(s, half)])
    mirror = np.array([1.0, -1.0])
    return centre * mirror, np.concatenate([left, right[::-1]]) * mirror


#: Gaps narrower than twice this between lane polygons (where lanes of highway-env's junctions
#: meet at an angle) are closed in the road boundaries (a morphological closing, m).
JUNCTION_CLOSING = 2.0
#: The road surface beyond the outermost lane edges (m): highway-env's drivers swing up to about
#: a metre out of their lanes through the curves of roundabouts and junctions, as real drivers
#: use a road's shoulder; the road boundaries lie this far outside the lanes.
SHOULDER = 1.5


def _boundaries(polys: list[np.ndarray]) -> list[np.ndarray]:
    """The closed outlines (exteriors and holes) of the road: the union of the lane polygons,
    the gaps of junctions closed (:data:`JUNCTION_CLOSING`), with a :data:`SHOULDER`."""
    import shapely

    lanes = [shapely.make_valid(shapely.Polygon(p)) for p in polys if len(p) >= 3]
    area = shapely.union_all(lanes).buffer(JUNCTION_CLOSING).buffer(SHOULDER - JUNCTION_CLOSING)
    rings = []
    for geom in getattr(area, "geoms", [area]):
        if geom.geom_type != "Polygon":
            continue
        rings.append(np.asarray(geom.exterior.coords, np.float64))
        rings += [np.asarray(r.coords, np.float64) for r in geom.interiors]
    return rings


def extend_exits(road: Any, length: float = 500.0) -> int:
    """Lets every exit of ``road`` go on straight for ``length`` m: an exit is a lane no lane
    continues although lanes leave its end node (an intersection's exit ends where the opposite
    approach starts, a lane width away). highway-env's drivers otherwise take the closest next
    lane at its end, that approach: a U-turn across the map's edge, which ``IntersectionEnv``
    hides by removing them (``_clear_vehicles``). Returns the number of lanes added."""
    from highway_env.road.lane import StraightLane

    graph = road.network.graph
    added = 0
    for _from, tos in list(graph.items()):
        for _to, lanes in list(tos.items()):
            if not graph.get(_to):
                continue  # a road leaving the map: vehicles drive on past its end anyway
            starts = [np.asarray(nxt.position(0.0, 0.0), float) for ls in graph[_to].values() for nxt in ls]
            ends = [np.asarray(lane.position(float(lane.length), 0.0), float) for lane in lanes]
            if any(np.hypot(*(st - e)) < 0.5 for st in starts for e in ends):
                continue
            away = f"{_to}:away-from-{_from}"
            for lane, e in zip(lanes, ends):
                h = float(lane.heading_at(float(lane.length)))
                ahead = e + length * np.array([np.cos(h), np.sin(h)])
                road.network.add_lane(
                    _to, away, StraightLane(e, ahead, width=float(lane.width_at(float(lane.length))),
                                            line_types=lane.line_types, speed_limit=lane.speed_limit),
                )  # fmt: skip
                added += 1
    return added


def make_environment(cfg: SimConfig, road_seed: int | None = None, render_mode: str | None = None) -> tuple:
    """highway-env's environment of scene ``cfg`` — its named environment, or on the procedural
    road ``road_seed`` (:mod:`.roads`) — reset with the scene's seed; and the road's parameters
    (``None`` for the named geometry)."""
    gym = _gym()
    reset_driver_classes()
    params = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # highway-env's deprecation notices of older env ids
        if road_seed is None:
            genv = gym.make(ENVS[cfg.env], config=cfg.highway_env_config(), render_mode=render_mode)
        else:
            from .roads import make_env, road_params

            params = road_params(cfg.env, road_seed)
            traffic = {**cfg.highway_env_config(), "vehicles_count": cfg.vehicles}
            genv = make_env(cfg.env, traffic, params, render_mode=render_mode)
        genv.reset(seed=int(cfg.seed))
    extend_exits(genv.unwrapped.road)
    if cfg.env == "roundabout":
        keep_to_curve_speed(genv.unwrapped.road)
    return genv, params


def scene_name(env: str, seed: int, road_seed: int | None = None) -> str:
    """``<env>-<seed>`` on the named environment's road, ``<env>-r<road seed>-<seed>`` on a
    procedural one (:mod:`.roads`)."""
    road = "" if road_seed is None else f"r{int(road_seed):06d}-"
    return f"{env}-{road}{int(seed):06d}"


def simulate_scene(env: str, seed: int, *, duration_s: float = 20.0, road_seed: int | None = None) -> Scene:
    """One seeded scene of ``env`` (:data:`ENVS`), ``duration_s`` at 10 Hz, as a ``Scene``;
    the same ``(env, seed, duration_s, road_seed)`` gives the same scene. ``road_seed``: the
    traffic on a procedural road of that seed (:mod:`.roads`; its parameters go into the
    scene's ``meta["road"]``) instead of the environment's fixed geometry."""
    cfg = config_for(env, seed, duration_s=duration_s)
    from highway_env.vehicle.behavior import IDMVehicle

    genv, road_params = make_environment(cfg, road_seed)
    base = genv.unwrapped
    road = base.road
    road.np_random = np.random.default_rng(int(seed))  # the drivers' own randomness, seeded too
    for i, v in enumerate(list(road.vehicles)):  # every driver is IDM/MOBIL, the controlled one too
        if not isinstance(v, IDMVehicle):
            road.vehicles[i] = IDMVehicle.create_from(v)
    n = int(round(duration_s * HZ)) + 1
    tracks: dict[int, np.ndarray] = {}
    where: dict[int, list] = {}  # each driver's lane, position, speed and heading per step
    routes: dict[int, list] = {}  # each driver's route as first seen, as closed loop keeps the ego's
    crashed: set[int] = set()
    for t in range(n):
        for v in road.vehicles:
            key = id(v)
            if key not in tracks:
                tracks[key] = np.full((n, 7), np.nan)
                where[key] = [None] * n
                routes[key] = list(getattr(v, "route", None) or [])
            tracks[key][t] = _state(v)
            where[key][t] = (v.lane_index, np.array(v.position, float), float(v.speed), float(v.heading))
            if v.crashed:
                crashed.add(key)
        if t + 1 < n:
            road.act()
            road.step(1.0 / HZ)
    genv.close()
    keys = list(tracks)
    full = [k for k in keys if k not in crashed and np.isfinite(tracks[k][:, 0]).all()]
    moving = [k for k in full if np.nanmean(np.hypot(tracks[k][:, 3], tracks[k][:, 4])) > 2.0]
    pool = moving or full
    if not pool:
        raise UnusableSceneError(f"{env} seed {seed}: no vehicle drove the whole scene without a crash")
    ego_key = pool[int(np.random.default_rng(int(seed)).integers(len(pool)))]
    ego = tracks[ego_key]
    commands = [  # the ego's route command per step (route.py's rule, as closed loop drives)
        route_command(road, SimpleNamespace(lane_index=li, position=pos, speed=v, heading=h), routes[ego_key])
        for li, pos, v, h in where[ego_key]
    ]
    agents = np.stack([tracks[k] for k in keys if k != ego_key]) if len(keys) > 1 else np.zeros((0, n, 7))
    allxy = np.concatenate([tr[:, :2] for tr in tracks.values()])
    allxy = allxy[np.isfinite(allxy[:, 0])]
    (x_lo, y_lo), (x_hi, y_hi) = allxy.min(0), allxy.max(0)
    lanes, polys = _lanes(road, x_lo, x_hi, -y_hi, -y_lo)  # lanes sampled in highway-env's frame
    scene = Scene(
        name=scene_name(env, seed, road_seed),
        ts=np.arange(n) / HZ,  # seconds from the first step, as the nuScenes scenes
        ego=ego,
        agents=agents,
        agent_type=np.array(["VEHICLE"] * len(agents)),
        lanes=lanes,
        lane_polygons=polys,
        boundaries=_boundaries(polys),
        map_name=f"highway-env:{ENVS[env]}" + ("" if road_seed is None else f":road-{int(road_seed)}"),
        lane_ids=[f"lane_{i}" for i in range(len(lanes))],
    )
    scene.meta = {
        "source": "highway-env",
        "env": env,
        "env_id": ENVS[env],
        "seed": int(seed),
        "duration_s": float(duration_s),
        "config": cfg.highway_env_config(),
        "driver": cfg.driver,
        "ego_crashed": False,
        "export_version": EXPORT_VERSION,
        "route_command": [int(c) for c in commands],
    }
    if road_seed is not None:
        scene.meta |= {"road_seed": int(road_seed), "road": road_params}
    return scene


def split_of(seed: int, *, test_every: int = 8, validation: bool = False) -> str:
    """``"test"`` for every ``test_every``-th seed, else ``"train"``: a split by seed, so no
    scene (nor any time of it) is in two splits. ``validation=True`` makes the seeds halfway
    between test seeds (``seed % test_every == test_every // 2``) ``"validation"``: scenes no
    model trains on, for every choice (checkpoints, K, thresholds, weights); the test seeds stay
    the same either way."""
    s, every = int(seed), int(test_every)
    if s % every == 0:
        return "test"
    return "validation" if validation and s % every == every // 2 else "train"
