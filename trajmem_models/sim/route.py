"""The driving command of a highway-env route: one rule for the exported scenes (training) and
for closed loop (docs/conventions.md, "Driving commands")."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..labels.job import command_of
from ..scene.vehicle import PACIFICA


def _rear_axle(v: Any) -> np.ndarray:
    """The vehicle's rear-axle pose in trajmem's frame (y up): ``(x, y, heading)``."""
    x, y, h = float(v.position[0]), -float(v.position[1]), -float(v.heading)
    d = PACIFICA.rear_axle_to_center
    return np.array([x - d * np.cos(h), y - d * np.sin(h), h])


def _route_lane(road: Any, index: tuple, lane_id: int) -> Any:
    """The lane of route entry ``index``: its own lane number, or (a segment given as ``None``,
    or a number the segment lacks) ``lane_id`` clipped to the segment's lanes."""
    a, b, lane = index
    lanes = road.network.graph[a][b]
    if lane is None or not 0 <= lane < len(lanes):
        lane = min(max(int(lane_id), 0), len(lanes) - 1)
    return lanes[lane]


def route_command(road: Any, ego: Any, route: list | None, horizon_s: float = 4.0) -> int:
    """The driving command of ``route`` (highway-env lane indices) for ``ego`` now: the route's
    point ``horizon_s`` ahead at the ego's speed (at least 2 m/s), in the ego's frame, through
    :func:`command_of`. "Straight" (1) without a route or where the ego is on none of its lanes."""
    if not route:
        return 1
    here = ego.lane_index
    at = [i for i, lane in enumerate(route) if lane[:2] == here[:2]]
    if not at:
        return 1
    s, _ = road.network.get_lane(here).local_coordinates(ego.position)
    left = float(s) + max(float(ego.speed), 2.0) * horizon_s
    lanes = [road.network.get_lane(here)] + [_route_lane(road, r, here[2]) for r in route[at[0] + 1 :]]
    for lane in lanes[:-1]:  # walk the route's lanes (highway-env's own walk can pick a missing lane)
        if left <= lane.length:
            break
        left -= lane.length
    else:
        lane = lanes[-1]
    point = lane.position(left, 0.0)
    local = _to_local(_rear_axle(ego), np.array([[point[0], -point[1], 0.0]]))
    return command_of(local[:, :2])


def _to_local(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    x0, y0, h0 = origin
    c, s = np.cos(h0), np.sin(h0)
    d = poses[..., :2] - (x0, y0)
    out = np.empty(poses.shape[:-1] + (3,))
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    out[..., 2] = np.unwrap(poses[..., 2] - h0)
    return out
