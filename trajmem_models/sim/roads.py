"""Procedural roads: highway-env road networks drawn from a road seed.

highway-env's named environments each drive on one fixed geometry, so a held-out scene of them
is new traffic on a training road. A *road seed* draws the geometry instead, with highway-env's
own road API (``RoadNetwork``, ``StraightLane``, ``CircularLane``, ``SineLane``) and its own
environments around it (no new simulator):

- ``highway``: 2–5 lanes of 3.0–4.0 m; a straight of 300–500 m where traffic starts (as many
  of the scene's vehicles as fit on it), then
  three sections, each an arc of radius 150–600 m turning 8–30° either way or a straight of
  150–400 m (highway-env's ``HighwayEnv`` with this network).
- ``merge``: highway-env's ``MergeGenericEnv``: 2–4 lanes, the lengths of the approach (80–200
  m), of the converging sine lane (50–120 m), of the parallel merge lane (50–150 m) and after
  it (90–200 m).
- ``roundabout``: highway-env's ``RoundaboutGenericEnv``: radius 15–32 m, 1–3 ring lanes.
  Its drivers keep to the ring's curve speed (``highway.keep_to_curve_speed``), as on the named one.
- ``intersection``: highway-env's ``IntersectionEnv`` geometry with lane width 3.0–4.0 m,
  right-turn radius 3–9 m beyond a lane width and approaches of 70–140 m. (The approaches meet
  at right angles: the turn lanes of highway-env's junction are quarter circles.)

:func:`road_params` draws the parameters of a road seed; :func:`make_env` builds the
environment for a scene's traffic config on that road. Splits by road seed follow the same
rule as traffic seeds (:func:`road_split_of`), so *train roads*, *validation roads* and *test
roads* never share a geometry.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from trajmem.errors import ConfigError

#: Environments with procedural roads (the names of :data:`.highway.ENVS`).
ROAD_ENVS = ("highway", "merge", "roundabout", "intersection")


def road_split_of(road_seed: int, *, test_every: int = 8, validation: bool = True) -> str:
    """``"test"`` / ``"validation"`` / ``"train"`` of a road seed — the rule of
    :func:`.highway.split_of` applied to road seeds."""
    from .highway import split_of

    return split_of(road_seed, test_every=test_every, validation=validation)


def road_seeds(split: str, n: int, *, start: int = 1) -> list[int]:
    """The first ``n`` road seeds ``>= start`` of ``split`` (``"train"``, ``"validation"`` or
    ``"test"``, :func:`road_split_of`)."""
    if split not in ("train", "validation", "test"):
        raise ConfigError(f"split must be 'train', 'validation' or 'test', got {split!r}")
    for name, v in (("n", n), ("start", start)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "start" else 0):
            raise ConfigError(f"{name} must be an integer >= {1 if name == 'start' else 0}, got {v!r}")
    out: list[int] = []
    s = start
    while len(out) < n:
        if road_split_of(s) == split:
            out.append(s)
        s += 1
    return out


def road_params(env: str, road_seed: int) -> dict[str, Any]:
    """The geometry of road ``road_seed`` of ``env`` (JSON-able; the same seed, the same road)."""
    if env not in ROAD_ENVS:
        raise ConfigError(f"no procedural roads for {env!r}: use one of {ROAD_ENVS}")
    if isinstance(road_seed, bool) or not isinstance(road_seed, (int, np.integer)) or road_seed < 0:
        raise ConfigError(f"road_seed must be a non-negative integer, got {road_seed!r}")
    rng = np.random.default_rng([int(road_seed), ROAD_ENVS.index(env), 7])
    u = lambda lo, hi: float(np.round(rng.uniform(lo, hi), 2))  # noqa: E731
    if env == "highway":
        sections = []
        for _ in range(3):
            if rng.random() < 0.7:
                sections.append(
                    {"kind": "arc", "radius": u(150, 600), "angle_deg": u(8, 30) * float(rng.choice([-1, 1]))}
                )
            else:
                sections.append({"kind": "straight", "length": u(150, 400)})
        return {
            "lanes": int(rng.integers(2, 6)),
            "lane_width": u(3.0, 4.0),
            "start_length": u(300, 500),
            "sections": sections,
        }
    if env == "merge":
        return {
            "lanes_count": int(rng.integers(2, 5)),
            "before_merge_length": u(80, 200),
            "converge_merge_length": u(50, 120),
            "parallel_merge_length": u(50, 150),
            "after_merge_length": u(90, 200),
        }
    if env == "roundabout":
        return {"roundabout_radius": u(15, 32), "roundabout_lanes": int(rng.integers(1, 4))}
    width = u(3.0, 4.0)
    return {"lane_width": width, "right_turn_radius": round(width + u(3, 9), 2), "access_length": u(70, 140)}


def highway_network(p: dict[str, Any]) -> Any:
    """A multi-lane highway of straights and arcs (``p`` from :func:`road_params`); nodes
    ``s0 → s1 → …``, lane 0 the leftmost, every lane continuous across sections."""
    from highway_env.road.lane import CircularLane, LineType, StraightLane
    from highway_env.road.road import RoadNetwork

    net = RoadNetwork()
    lanes, w = int(p["lanes"]), float(p["lane_width"])
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    kinds = [[c if i == 0 else s, c if i == lanes - 1 else n] for i in range(lanes)]
    pos, h = np.zeros(2), 0.0  # lane 0's centre and the heading (highway-env's frame, y down)
    sections: list[dict[str, Any]] = [
        {"kind": "straight", "length": float(p["start_length"])},
        *p["sections"],
    ]
    for k, sec in enumerate(sections):
        d, right = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
        if sec["kind"] == "straight":
            length = float(sec["length"])
            for i in range(lanes):
                a = pos + i * w * right
                net.add_lane(
                    f"s{k}",
                    f"s{k + 1}",
                    StraightLane(a, a + length * d, width=w, line_types=kinds[i], speed_limit=30),
                )
            pos = pos + length * d
            continue
        radius, phi = float(sec["radius"]), np.radians(float(sec["angle_deg"]))
        turn_right = phi > 0  # heading grows: a right turn on highway-env's y-down screen
        centre = pos + radius * right if turn_right else pos - radius * right
        start = h - np.pi / 2 if turn_right else h + np.pi / 2
        for i in range(lanes):
            r = radius - i * w if turn_right else radius + i * w
            net.add_lane(
                f"s{k}",
                f"s{k + 1}",
                CircularLane(
                    centre,
                    r,
                    start,
                    start + phi,
                    clockwise=turn_right,
                    width=w,
                    line_types=kinds[i],
                    speed_limit=30,
                ),
            )
        end = start + phi
        pos = centre + radius * np.array([np.cos(end), np.sin(end)])
        h += phi
    return net


def _intersection_network(p: dict[str, Any]) -> Any:
    """highway-env's 4-way intersection (``IntersectionEnv._make_road``) with the lane width,
    turn radius and access length of ``p``; node names and priorities as highway-env's, so its
    traffic spawning and routes apply unchanged."""
    from highway_env.road.lane import CircularLane, LineType, StraightLane
    from highway_env.road.road import RoadNetwork

    lane_width = float(p["lane_width"])
    right_turn_radius = float(p["right_turn_radius"])
    left_turn_radius = right_turn_radius + lane_width
    outer_distance = right_turn_radius + lane_width / 2
    access_length = float(p["access_length"])
    net = RoadNetwork()
    n, c, s = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
    for corner in range(4):
        angle = np.radians(90 * corner)
        priority = 3 if corner % 2 else 1
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        kw = {"width": lane_width, "priority": priority, "speed_limit": 10.0}
        start = rot @ np.array([lane_width / 2, access_length + outer_distance])
        end = rot @ np.array([lane_width / 2, outer_distance])
        net.add_lane(f"o{corner}", f"ir{corner}", StraightLane(start, end, line_types=[s, c], **kw))
        r_center = rot @ np.array([outer_distance, outer_distance])
        net.add_lane(
            f"ir{corner}",
            f"il{(corner - 1) % 4}",
            CircularLane(
                r_center,
                right_turn_radius,
                angle + np.radians(180),
                angle + np.radians(270),
                line_types=[n, c],
                **kw,
            ),
        )
        l_center = rot @ np.array([-left_turn_radius + lane_width / 2, left_turn_radius - lane_width / 2])
        net.add_lane(
            f"ir{corner}",
            f"il{(corner + 1) % 4}",
            CircularLane(
                l_center,
                left_turn_radius,
                angle,
                angle + np.radians(-90),
                clockwise=False,
                line_types=[n, n],
                **{**kw, "priority": priority - 1},
            ),
        )
        start = rot @ np.array([lane_width / 2, outer_distance])
        end = rot @ np.array([lane_width / 2, -outer_distance])
        net.add_lane(
            f"ir{corner}", f"il{(corner + 2) % 4}", StraightLane(start, end, line_types=[s, n], **kw)
        )
        start = rot @ np.flip([lane_width / 2, access_length + outer_distance], axis=0)
        end = rot @ np.flip([lane_width / 2, outer_distance], axis=0)
        net.add_lane(
            f"il{(corner - 1) % 4}", f"o{(corner - 1) % 4}", StraightLane(end, start, line_types=[n, c], **kw)
        )
    return net


def make_env(env: str, config: dict[str, Any], params: dict[str, Any], render_mode: str | None = None) -> Any:
    """highway-env's environment of ``env`` on the road ``params``, with the traffic
    ``config`` (:meth:`.highway.SimConfig.highway_env_config`)."""
    from highway_env.envs.highway_env import HighwayEnv
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.merge_env import MergeGenericEnv
    from highway_env.envs.roundabout_env import RoundaboutGenericEnv
    from highway_env.road.road import Road
    from highway_env.vehicle.kinematics import Vehicle

    if env == "highway":

        class ProceduralHighway(HighwayEnv):
            def _create_road(self) -> None:
                self.road = Road(
                    network=highway_network(params),
                    np_random=self.np_random,
                    record_history=self.config["show_trajectories"],
                    neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
                )

            def _create_vehicles(self) -> None:  # HighwayEnv's, spawning on the first straight
                from highway_env import utils

                others_type = utils.class_from_path(self.config["other_vehicles_type"])
                self.controlled_vehicles = []
                ego = Vehicle.create_random(
                    self.road, speed=25, lane_from="s0", lane_to="s1", spacing=self.config["ego_spacing"]
                )
                ego = self.action_type.vehicle_class(self.road, ego.position, ego.heading, ego.speed)
                self.controlled_vehicles.append(ego)
                self.road.vehicles.append(ego)
                for _ in range(self.config["vehicles_count"]):
                    v = others_type.create_random(
                        self.road, lane_from="s0", lane_to="s1", spacing=1 / self.config["vehicles_density"]
                    )
                    v.randomize_behavior()
                    lane = self.road.network.get_lane(v.lane_index)
                    if lane.local_coordinates(v.position)[0] > lane.length - 20:
                        break  # the first straight is full: highway-env would place it off the road
                    self.road.vehicles.append(v)

        cfg = {**config, "lanes_count": int(params["lanes"])}
        return ProceduralHighway(config=cfg, render_mode=render_mode)
    if env == "merge":
        return MergeGenericEnv(config={**config, **params}, render_mode=render_mode)
    if env == "roundabout":
        return RoundaboutGenericEnv(config={**config, **params}, render_mode=render_mode)
    if env == "intersection":

        class ProceduralIntersection(IntersectionEnv):
            def _make_road(self) -> None:
                from highway_env.road.regulation import RegulatedRoad

                self.road = RegulatedRoad(
                    network=_intersection_network(params),
                    np_random=self.np_random,
                    record_history=self.config["show_trajectories"],
                    neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
                )

        return ProceduralIntersection(config=config, render_mode=render_mode)
    raise ConfigError(f"no procedural roads for {env!r}: use one of {ROAD_ENVS}")
