"""A PDM-style evaluator for scenes of agent boxes and road geometry (the built-in
``LabelProvider``).

For each candidate of a scene time: track it from the current ego state at 10 Hz (see
:mod:`.tracker`), then score the tracked 4 s against the logged agents (non-reactive replay):

- **NC** (no at-fault collision): ego and agent boxes (separating-axis test, exact for
  rectangles), judged at the first step they touch. A collision is not at fault when the ego
  is stopped (< 5e-3 m/s) or the agent hits it from behind (agent centre behind the ego's
  rear edge); agents already overlapping the ego at t = 0 are ignored (annotation overlap).
  An at-fault collision with a vehicle, pedestrian or cyclist gives 0, with a static object
  (cone, barrier) 0.5.
- **DAC**: every corner of the ego footprint inside the drivable area at every step
  (shapely, prepared, vectorised ``contains_xy``).
- **TTC**: at every step, the ego box moved ahead at its current velocity for 0.1 … 1.0 s
  against the agents' logged boxes at those times; any at-fault overlap gives 0.
- **C**: comfort bounds of DESIGN.md on the tracked states, derivatives by a Savitzky–Golay
  filter (window 15, order 2) as nuPlan computes them.
- **EP**: progress along the route, which is the logged human path (NAVSIM's route and
  reference planner are not in the data: the tracked human trajectory stands in for the
  PDM-Closed reference). Progress is the arc length gained along the route; EP = progress /
  max(progress of this candidate, of the human), each counted only when it passes NC and DAC,
  and 1 when that maximum is under 5 m.
- **PDMS** = NC · DAC · (5·EP + 5·TTC + 2·C) / 12.
- v2 terms the map supports: **DDC** (driving-direction compliance: distance driven against
  the direction of the nearest lane centre line, ≤ 2 m → 1, ≤ 6 m → 0.5, else 0) and **LK**
  (lane keeping: 0 when the ego is more than 0.5 m from the nearest lane centre line for more
  than 2 s in a row).

Simplifications against NAVSIM: box centres instead of rear axles; lateral collisions are
always at fault (NAVSIM excuses some when the ego stays in its lane); no traffic lights, stop
lines or crosswalks exist in the data; the human stands in for the reference planner.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.signal import savgol_filter

from trajmem.errors import ConfigError, ShapeError
from trajmem.kinematics import COMFORT

from .scene import HZ, STATIC_TYPES, Scene
from .tracker import DT, track

VERSION = "trajmem-pdm-1"
STOPPED = 5e-3
TTC_HORIZON = 1.0
AGENT_RADIUS = 80.0
FIELDS = ("nc", "dac", "ttc", "c", "ep", "pdms", "ddc", "lk", "progress")


@dataclass(frozen=True)
class Labels:
    """Sub-scores ``(B, K)`` float32 of every candidate; ``progress`` in metres."""

    nc: np.ndarray
    dac: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    ep: np.ndarray
    pdms: np.ndarray
    ddc: np.ndarray
    lk: np.ndarray
    progress: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f: getattr(self, f) for f in FIELDS}


def pdm_score(nc, dac, ep, ttc, c):
    """NAVSIM v1's PDMS = NC · DAC · (5·EP + 5·TTC + 2·C) / 12 (arrays broadcast)."""
    return (
        np.asarray(nc) * np.asarray(dac) * (5 * np.asarray(ep) + 5 * np.asarray(ttc) + 2 * np.asarray(c)) / 12
    )


def boxes_overlap(c1, h1, l1, w1, c2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test of oriented rectangles (centres ``(..., 2)``, headings, lengths,
    widths; broadcast): True where they overlap."""
    d = c2 - c1
    u1 = np.stack([np.cos(h1), np.sin(h1)], -1)
    v1 = np.stack([-np.sin(h1), np.cos(h1)], -1)
    u2 = np.stack([np.cos(h2), np.sin(h2)], -1)
    v2 = np.stack([-np.sin(h2), np.cos(h2)], -1)
    sep = np.zeros(np.broadcast_shapes(d.shape[:-1], np.shape(h1), np.shape(h2)), dtype=bool)
    for a in (u1, v1, u2, v2):

        def proj(x, a=a):
            return np.abs((x * a).sum(-1))

        r = 0.5 * l1 * proj(u1) + 0.5 * w1 * proj(v1) + 0.5 * l2 * proj(u2) + 0.5 * w2 * proj(v2)
        sep |= proj(d) > r
    return ~sep


def comfort(speed: np.ndarray, yaw_rate: np.ndarray) -> np.ndarray:
    """``(N,)`` 1.0 where tracked ``(N, S)`` states at 10 Hz respect the comfort bounds."""
    win = min(15, speed.shape[1] - (1 - speed.shape[1] % 2))
    kw = dict(window_length=win, polyorder=2, delta=DT, axis=1, mode="interp")
    lon = savgol_filter(speed, deriv=1, **kw)
    lon_jerk = savgol_filter(speed, deriv=2, **kw)
    yaw = savgol_filter(yaw_rate, deriv=0, **kw)
    yaw_acc = savgol_filter(yaw_rate, deriv=1, **kw)
    lat = speed * yaw
    jerk = savgol_filter(np.hypot(lon, lat), deriv=1, **kw)
    b = COMFORT
    ok = (lon >= b.min_lon_accel) & (lon <= b.max_lon_accel) & (np.abs(lat) <= b.max_abs_lat_accel)
    ok &= (np.abs(jerk) <= b.max_abs_jerk) & (np.abs(lon_jerk) <= b.max_abs_lon_jerk)
    ok &= (np.abs(yaw) <= b.max_abs_yaw_rate) & (np.abs(yaw_acc) <= b.max_abs_yaw_accel)
    return ok.all(1).astype(np.float64)


class PDMEvaluator:
    """The built-in :class:`LabelProvider` for :class:`Scene` objects (see the module text)."""

    version = VERSION

    def __init__(self, scenes: Sequence[Scene] | Mapping[str, Scene]) -> None:
        items = scenes.values() if isinstance(scenes, Mapping) else scenes
        self.scenes = {s.name: s for s in items}
        if not self.scenes:
            raise ConfigError("PDMEvaluator needs at least one scene")

    def label(self, scene_time: Sequence[tuple[str, int]], candidates: np.ndarray) -> Labels:
        """Sub-scores ``(B, K)`` of ``candidates (B, K, 8, 3)`` (ego frame of each scene time)
        for ``scene_time`` = B pairs ``(scene name, time index)``."""
        cand = np.asarray(candidates)
        if cand.ndim != 4 or cand.shape[2:] != (8, 3):
            raise ShapeError(f"candidates must be (B, K, 8, 3), got {cand.shape}")
        if len(scene_time) != len(cand):
            raise ShapeError(f"{len(scene_time)} scene times for {len(cand)} candidate sets")
        if not np.isfinite(cand).all():
            raise ShapeError("candidates hold NaN or infinite values")
        rows = [self.label_one(*self._scene_time(st), cand[i]) for i, st in enumerate(scene_time)]
        return Labels(**{f: np.stack([r[f] for r in rows]).astype(np.float32) for f in FIELDS})

    def _scene_time(self, st) -> tuple[Scene, int]:
        name, t = st
        if name not in self.scenes:
            raise ConfigError(f"unknown scene {name!r}; have {sorted(self.scenes)}")
        scene = self.scenes[name]
        t = int(t)
        if not 0 <= t < scene.n_steps - 40:
            raise ConfigError(
                f"time index {t} of scene {name!r} has no 4 s of logged future (0..{scene.n_steps - 41})"
            )
        return scene, t

    def human(self, scene: Scene, t: int) -> np.ndarray:
        """The logged future ``(8, 3)`` in the ego frame of ``t``."""
        return scene.window(t)[1]

    def label_one(self, scene: Scene, t: int, cand: np.ndarray) -> dict[str, np.ndarray]:
        """Sub-scores ``(K,)`` of ``cand (K, 8, 3)``; the human is scored beside them."""
        k = len(cand)
        allc = np.concatenate([cand.astype(np.float64), self.human(scene, t)[None].astype(np.float64)])
        speed0 = float(np.hypot(*scene.ego[t, 3:5]))
        tr = track(allc, speed0)
        s = tr.x.shape[1]
        world = scene.to_world(t, tr.poses)  # (K+1, S, 3)
        el, ew = scene.ego[t, 5], scene.ego[t, 6]
        ag = scene.agents[:, t : t + s]  # (A, S, 7) logged, non-reactive
        near = np.isfinite(ag[:, 0, 0]) & (np.hypot(*(ag[:, 0, :2] - scene.ego[t, :2]).T) < AGENT_RADIUS)
        near |= np.isfinite(ag[:, :, 0]).any(1) & (
            np.nanmin(
                np.hypot(ag[:, :, 0] - scene.ego[t, 0], ag[:, :, 1] - scene.ego[t, 1]), axis=1, initial=1e9
            )
            < AGENT_RADIUS
        )
        ag, types = ag[near], scene.agent_type[near]
        start_overlap = boxes_overlap(
            scene.ego[t, :2], scene.ego[t, 2], el, ew, ag[:, 0, :2], ag[:, 0, 2], ag[:, 0, 5], ag[:, 0, 6]
        )
        start_overlap &= np.isfinite(ag[:, 0, 0])
        ag, types = ag[~start_overlap], types[~start_overlap]
        static = np.isin(types, STATIC_TYPES)
        nc, coll = self._collisions(world, tr.speed, el, ew, ag, static)
        ttc = self._ttc(world, tr.speed, el, ew, ag, coll)
        dac = self._dac(scene, world, el, ew)
        c = comfort(tr.speed, tr.yaw_rate)
        prog = self._progress(scene, t, world)
        passes = (nc > 0) & (dac > 0)
        ref = prog[-1] if passes[-1] else 0.0
        best = np.maximum(np.where(passes, prog, 0.0), ref)
        ep = np.where(best < 5.0, 1.0, np.clip(prog / np.maximum(best, 1e-9), 0.0, 1.0))
        ddc, lk = self._lanes(scene, world)
        out = {"nc": nc, "dac": dac, "ttc": ttc, "c": c, "ep": ep, "ddc": ddc, "lk": lk, "progress": prog}
        out["pdms"] = pdm_score(nc, dac, ep, ttc, c)
        return {f: v[:k] for f, v in out.items()} | {"_human": {f: v[k] for f, v in out.items()}}

    # -- terms ------------------------------------------------------------------------------
    @staticmethod
    def _at_fault(world, speed, ag_xy, ego_len) -> np.ndarray:
        """At fault unless the ego is stopped or the agent is behind the ego's rear edge."""
        d = ag_xy - world[..., None, :2]
        lon = d[..., 0] * np.cos(world[..., None, 2]) + d[..., 1] * np.sin(world[..., None, 2])
        return (speed[..., None] >= STOPPED) & (lon > -0.5 * ego_len)

    @staticmethod
    def _box_hits(ego_xy, ego_h, el, ew, ag) -> tuple[np.ndarray, np.ndarray]:
        """``(hit (N, S, A), agent centres (S, A, 2))``: ego boxes at ``ego_xy (N, S, 2)``,
        ``ego_h (N, S)`` against the agents ``ag (A, S, 7)``; a centre-distance test first, the
        separating-axis test only for the pairs it leaves."""
        valid = np.isfinite(ag[:, :, 0]).T  # (S, A)
        axy = np.nan_to_num(ag[:, :, :2]).transpose(1, 0, 2)  # (S, A, 2)
        ah, al, aw = (np.nan_to_num(ag[:, :, c]).T for c in (2, 5, 6))
        reach = np.hypot(el, ew) / 2 + np.hypot(al, aw) / 2  # (S, A)
        dist = np.linalg.norm(ego_xy[:, :, None] - axy[None], axis=-1)  # (N, S, A)
        cand = (dist < reach[None]) & valid[None]
        hit = np.zeros_like(cand)
        if cand.any():
            i, j, a = np.nonzero(cand)
            hit[i, j, a] = boxes_overlap(
                ego_xy[i, j], ego_h[i, j], el, ew, axy[j, a], ah[j, a], al[j, a], aw[j, a]
            )
        return hit, axy

    def _collisions(self, world, speed, el, ew, ag, static):
        n, s = world.shape[:2]
        if len(ag) == 0:
            return np.ones(n), np.zeros((n, s, 0), bool)
        hit, axy = self._box_hits(world[..., :2], world[..., 2], el, ew, ag)
        # as NAVSIM, a collision is judged once, at the first step the boxes touch: an agent of
        # the non-reactive replay that drives on through the ego does not turn it into a new one
        first = hit & (np.cumsum(hit, axis=1) == 1)
        fault = first & self._at_fault(world, speed, axy[None], el)
        moving_hit = (fault & ~static[None, None]).any((1, 2))
        static_hit = (fault & static[None, None]).any((1, 2))
        nc = np.where(moving_hit, 0.0, np.where(static_hit, 0.5, 1.0))
        return nc, fault

    def _ttc(self, world, speed, el, ew, ag, coll):
        n, s = world.shape[:2]
        if len(ag) == 0:
            return np.ones(n)
        bad = coll.any((1, 2))
        heading = np.stack([np.cos(world[..., 2]), np.sin(world[..., 2])], -1)
        for step in range(1, int(round(TTC_HORIZON * HZ)) + 1):
            fut = ag[:, np.minimum(np.arange(s) + step, s - 1)]  # (A, S, 7): agents at t + δ
            moved = world[..., :2] + (speed * step * DT)[..., None] * heading
            hit, axy = self._box_hits(moved, world[..., 2], el, ew, fut)
            bad |= (hit & self._at_fault(world, speed, axy[None], el)).any((1, 2))
        return np.where(bad, 0.0, 1.0)

    @staticmethod
    def _dac(scene: Scene, world, el, ew):
        c, s = np.cos(world[..., 2]), np.sin(world[..., 2])
        ok = np.ones(world.shape[:2], bool)
        for fx, fy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            x = world[..., 0] + fx * 0.5 * el * c - fy * 0.5 * ew * s
            y = world[..., 1] + fx * 0.5 * el * s + fy * 0.5 * ew * c
            ok &= shapely.contains_xy(scene.drivable_area, x, y)
        return ok.all(1).astype(np.float64)

    @staticmethod
    def _route(scene: Scene, t: int):
        path = scene.ego[t:, :2]
        path = path[np.isfinite(path).all(1)]
        step = np.linalg.norm(np.diff(path, axis=0), axis=1)
        path = np.concatenate([path[:1], path[1:][step > 0.05]])
        if len(path) < 2:  # a standstill log: the route is the current heading
            h = scene.ego[t, 2]
            path = np.array([scene.ego[t, :2], scene.ego[t, :2] + 1.0 * np.array([np.cos(h), np.sin(h)])])
        d = path[-1] - path[-2]
        ext = path[-1] + 50.0 * d / np.linalg.norm(d)
        return shapely.LineString(np.concatenate([path, ext[None]]))

    def _progress(self, scene: Scene, t: int, world) -> np.ndarray:
        route = self._route(scene, t)
        start = shapely.line_locate_point(route, shapely.points(scene.ego[t, :2]))
        end = shapely.line_locate_point(route, shapely.points(world[:, -1, :2]))
        return end - start

    @staticmethod
    def _lanes(scene: Scene, world) -> tuple[np.ndarray, np.ndarray]:
        n, s = world.shape[:2]
        lines = scene.lane_lines
        if len(lines) == 0:
            return np.ones(n), np.ones(n)
        pts = shapely.points(world[..., :2].reshape(-1, 2))
        inp, tree_idx = scene.lane_tree.query_nearest(pts, return_distance=False, all_matches=False)
        lane = np.empty(len(pts), np.int64)
        lane[inp] = tree_idx
        ln = lines[lane]
        along = shapely.line_locate_point(ln, pts)
        a = shapely.get_coordinates(shapely.line_interpolate_point(ln, np.maximum(along - 0.5, 0)))
        b = shapely.get_coordinates(shapely.line_interpolate_point(ln, along + 0.5))
        lane_dir = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0]).reshape(n, s)
        dist = shapely.distance(ln, pts).reshape(n, s)
        against = (np.cos(world[..., 2] - lane_dir) < 0) & (dist < 2.0)
        step = np.concatenate([np.zeros((n, 1)), np.linalg.norm(np.diff(world[..., :2], axis=1), axis=-1)], 1)
        oncoming = (step * against).sum(1)
        ddc = np.where(oncoming <= 2.0, 1.0, np.where(oncoming <= 6.0, 0.5, 0.0))
        off = dist > 0.5
        run = np.zeros(n)
        longest = np.zeros(n)
        for j in range(s):
            run = np.where(off[:, j], run + 1, 0)
            longest = np.maximum(longest, run)
        lk = np.where(longest > 2.0 * HZ, 0.0, 1.0)
        return ddc, lk
