"""The built-in PDM evaluator (a ``LabelProvider``): NAVSIM v2.2's ``PDMScorer`` definitions on
scenes of agent boxes and road geometry, in vectorised numpy and shapely, with no NAVSIM or
nuPlan import (users without NAVSIM run this; :class:`~.navsim_scorer.NavsimScorer` is the
reference it is measured against, ``benchmarks/bench_navsim_agreement.py``).

For each scene time, the logged human future (the reference proposal, index 0) and every
candidate are tracked from the logged ego state at 10 Hz by the port of NAVSIM's LQR and bicycle
model (:mod:`.tracker`), then scored against the logged agents (non-reactive replay) on the map
layers, route and centre line that :class:`~.scene.Scene` gives both evaluators:

- ego footprint: nuPlan's Pacifica around the rear axle (:mod:`.vehicle`);
- ego areas per step: *multiple lanes* (corners in more than one lane polygon and in none all
  four), *non-drivable* (a corner in no ROADBLOCK / DRIVABLE_AREA polygon), *oncoming* (the
  centre in no on-route lane);
- **NC**: the first contact with each track decides; not at fault when the ego is stopped
  (≤ 0.05 m/s) or the track is behind the rear axle (> 150°); at fault when the track is stopped
  (≤ 0.05 m/s at its first observation, or a static object), when the ego's front edge touches
  it, or for a lateral contact while the ego spans lanes or leaves the drivable area; 0 for a
  vehicle, pedestrian or cyclist, 0.5 for a static object;
- **DAC**: 0 if the ego is non-drivable at any step; **DDC**: the worst rolling 1 s sum of
  distance driven in oncoming lanes, < 2 m → 1, < 6 m → 0.5, else 0; **TLC** = 1 (no traffic
  lights in the data);
- **TTC**: the ego box at steps 0 … 3.1 s projected 0, 0.3, 0.6, 0.9 s ahead at its speed
  against the agents at those times; the first contact with each track decides; at fault when
  the track is ahead (< 30°), or the ego spans lanes / is off-road and the track is not behind;
- **EP**: progress of the centre along the route centre line, normalised against the reference
  proposal only (NAVSIM scores each submission beside one reference planner; here the logged
  human stands in for PDM-Closed), each masked by its multiplicative metrics; 1 when the larger
  is under 5 m. ``ep`` uses NC·DAC (v1), EPDMS uses NC·DAC·DDC·TLC (v2);
- **LK**: 0 when the centre stays more than 0.5 m from the centre line for 21 consecutive steps
  (NAVSIM's ``ceil(2.0 / 0.1)``); **C**: NAVSIM's comfort on the 41 tracked states (v1);
  **HC**: the same on 14 logged history states (t−1.5 … t−0.2 s, as NAVSIM samples its past
  trajectory) followed by the tracked states; **EC** needs the previous frame's plan: NaN, and
  its weight drops out, as NAVSIM does;
- ``pdms`` = NC·DAC·(5·EP + 5·TTC + 2·C)/12 (v1), ``epdms`` = NC·DAC·DDC·TLC·(5·EP + 5·TTC +
  2·LK + 2·HC)/14 (v2 with EC absent).

What stays different from NAVSIM is listed in ``benchmarks/README.md`` with the measured
agreement; the inputs (map from lane polygons, the route as the lanes the human drove, the
human as reference planner) are shared and so are no difference between the two.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from trajmem.errors import ConfigError, ShapeError

from ..dynamics.comfort import is_comfortable
from ..dynamics.tracker import DT, reference, simulate
from ..scene.scene import AGENT_TYPES, HZ, Scene, points_in
from ..scene.vehicle import PACIFICA

VERSION = "trajmem-pdm-3"  # 3: the ego starts at the steering angle of its logged yaw rate
STOPPED_TTC = 5e-3  # ego speed below which TTC is not judged (m/s)
STOPPED_COLLISION = 5e-2  # ego / track speed below which it counts as stopped in NC (m/s)
PROGRESS_THRESHOLD = 5.0
FIELDS = ("nc", "dac", "ttc", "c", "ep", "pdms", "ddc", "lk", "progress", "tlc", "hc", "ec", "epdms")
TTC_STEPS = np.arange(0, int(1.0 * 10), 3)  # NAVSIM: 0, 3, 6, 9 steps of 0.1 s
DDC_HORIZON = int(1.0 / DT)
LK_STEPS = int(np.ceil(2.0 / DT))  # 21: NAVSIM's ceil(2.0 / 0.1)
HISTORY_STEPS = 14


@dataclass(frozen=True)
class Labels:
    """Sub-scores ``(B, K)`` float32 of every candidate; ``progress`` in metres; ``ec`` NaN
    where no previous plan exists."""

    nc: np.ndarray
    dac: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    ep: np.ndarray
    pdms: np.ndarray
    ddc: np.ndarray
    lk: np.ndarray
    progress: np.ndarray
    tlc: np.ndarray
    hc: np.ndarray
    ec: np.ndarray
    epdms: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f: getattr(self, f) for f in FIELDS}


def pdm_score(nc, dac, ep, ttc, c):
    """NAVSIM v1's PDMS = NC · DAC · (5·EP + 5·TTC + 2·C) / 12 (arrays broadcast)."""
    return (
        np.asarray(nc) * np.asarray(dac) * (5 * np.asarray(ep) + 5 * np.asarray(ttc) + 2 * np.asarray(c)) / 12
    )


def epdm_score(nc, dac, ddc, tlc, ep, ttc, lk, hc, ec=np.nan):
    """NAVSIM v2's EPDMS = NC·DAC·DDC·TLC·(5·EP + 5·TTC + 2·LK + 2·HC + 2·EC)/16; where EC is NaN
    its term and weight drop out (/14), as NAVSIM's ``compute_final_scores`` does."""
    ec = np.asarray(ec, np.float64)
    has = np.isfinite(ec)
    num = 5 * np.asarray(ep) + 5 * np.asarray(ttc) + 2 * np.asarray(lk) + 2 * np.asarray(hc)
    num = num + np.where(has, 2 * np.nan_to_num(ec), 0.0)
    den = np.where(has, 16.0, 14.0)
    return np.asarray(nc) * np.asarray(dac) * np.asarray(ddc) * np.asarray(tlc) * num / den


def pairwise_progress(progress: np.ndarray, multi: np.ndarray) -> np.ndarray:
    """EP of every proposal against proposal 0 (the reference): ``progress``, ``multi (N,)``."""
    masked = progress * multi
    norm = np.maximum(masked[0], masked)
    return np.where(norm > PROGRESS_THRESHOLD, np.clip(progress / np.where(norm > 0, norm, 1.0), 0, 1), 1.0)


def boxes_overlap(c1, h1, l1, w1, c2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test of oriented rectangles (centres ``(..., 2)``, headings, lengths,
    widths; broadcast): True where they overlap or touch."""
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


def ego_coords(states: np.ndarray) -> np.ndarray:
    """``(N, S, 5, 2)`` footprint corners FL, RL, RR, FR and the centre from rear-axle states."""
    v = PACIFICA
    h = states[..., 2]
    c, s = np.cos(h), np.sin(h)
    cx = states[..., 0] + v.rear_axle_to_center * c
    cy = states[..., 1] + v.rear_axle_to_center * s
    out = np.empty(states.shape[:2] + (5, 2))
    for i, (lon, lat) in enumerate(
        ((v.half_length, v.half_width), (-v.half_length, v.half_width), (-v.half_length, -v.half_width))
        + ((v.half_length, -v.half_width), (0.0, 0.0))
    ):
        out[..., i, 0] = cx + lon * c - lat * s
        out[..., i, 1] = cy + lon * s + lat * c
    return out


def _angle_to(states: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Angle (rad) between each ego heading and the direction from its rear axle to ``xy``."""
    d = xy - states[..., :2]
    with np.errstate(invalid="ignore", divide="ignore"):  # a track at the rear axle: NaN, as nuPlan
        u = d / np.linalg.norm(d, axis=-1)[..., None]
        return np.arccos(np.cos(states[..., 2]) * u[..., 0] + np.sin(states[..., 2]) * u[..., 1])


@dataclass(frozen=True)
class _Agents:
    """The logged tracks of a scene time over the horizon: ``xy (S, A, 2)``, ``box (S, A, 3)``
    heading/length/width, ``valid (S, A)``; per track its class (``dynamic``: nuPlan's agent
    types) and ``stopped`` at its first observation."""

    xy: np.ndarray
    box: np.ndarray
    valid: np.ndarray
    dynamic: np.ndarray
    stopped: np.ndarray

    @classmethod
    def of(cls, scene: Scene, t: int, steps: int) -> _Agents:
        near = scene.near_agents(t, steps=steps)
        ag = scene.agents[near, t : t + steps]  # (A, S, 7)
        valid = np.isfinite(ag[..., 0]).T
        first = np.argmax(valid, axis=0)
        a = np.arange(ag.shape[0])
        speed0 = np.hypot(ag[a, first, 3], ag[a, first, 4])
        dynamic = np.isin(scene.agent_type[near], AGENT_TYPES)
        return cls(
            xy=np.nan_to_num(ag[..., :2]).transpose(1, 0, 2),
            box=np.nan_to_num(ag[..., [2, 5, 6]]).transpose(1, 0, 2),
            valid=valid,
            dynamic=dynamic,
            stopped=~dynamic | ~(np.nan_to_num(speed0) > STOPPED_COLLISION),
        )

    def within(self, xy: np.ndarray, margin: float) -> _Agents:
        """The tracks that come within ``margin`` m of the bounding box of ``xy (..., 2)`` (the
        others cannot touch the ego: dropping them changes no score, only the cost)."""
        lo, hi = xy.reshape(-1, 2).min(0) - margin, xy.reshape(-1, 2).max(0) + margin
        inside = self.valid & (self.xy >= lo).all(-1) & (self.xy <= hi).all(-1)
        keep = inside.any(0)
        return _Agents(
            xy=self.xy[:, keep],
            box=self.box[:, keep],
            valid=self.valid[:, keep],
            dynamic=self.dynamic[keep],
            stopped=self.stopped[keep],
        )

    def polygons(self, step: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Footprints of tracks ``idx`` at ``step`` (arrays of one length)."""
        xy, (h, length, width) = self.xy[step, idx], self.box[step, idx].T
        c, s = np.cos(h), np.sin(h)
        corners = [(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)]
        pts = np.stack(
            [
                np.stack(
                    [
                        xy[:, 0] + lo * length * c - la * width * s,
                        xy[:, 1] + lo * length * s + la * width * c,
                    ],
                    -1,
                )
                for lo, la in corners
            ],
            axis=1,
        )
        return shapely.polygons(pts)


def _hits(ego_xy: np.ndarray, ego_h: np.ndarray, agents: _Agents, steps: np.ndarray) -> np.ndarray:
    """``(N, len(steps), A)`` ego boxes (centres ``(N, len(steps), 2)``) touching the tracks at
    ``steps``: a centre-distance test first, the separating-axis test for the pairs it leaves."""
    v = PACIFICA
    axy, abox, valid = agents.xy[steps], agents.box[steps], agents.valid[steps]
    reach = np.hypot(v.length, v.width) / 2 + np.hypot(abox[..., 1], abox[..., 2]) / 2
    dx = ego_xy[:, :, None, 0] - axy[None, ..., 0]
    dy = ego_xy[:, :, None, 1] - axy[None, ..., 1]
    cand = (dx * dx + dy * dy <= (reach * reach)[None]) & valid[None]
    hit = np.zeros_like(cand)
    if cand.any():
        i, j, a = np.nonzero(cand)
        hit[i, j, a] = boxes_overlap(
            ego_xy[i, j],
            ego_h[i, j],
            v.length,
            v.width,
            axy[j, a],
            abox[j, a, 0],
            abox[j, a, 1],
            abox[j, a, 2],
        )
    return hit


@dataclass(frozen=True)
class _Areas:
    """Where the ego is at each step ``(N, S)``, as NAVSIM's scorer classifies it: spanning lanes
    (corners in more than one lane and in none all four), off the drivable area, not on the route
    (oncoming), the centre in an intersection, the rear axle in an intersection."""

    multiple: np.ndarray
    nondrivable: np.ndarray
    oncoming: np.ndarray
    centre_inter: np.ndarray
    rear_inter: np.ndarray

    @property
    def spans(self) -> np.ndarray:
        return self.multiple | self.nondrivable


def _ego_areas(scene: Scene, t: int, states: np.ndarray, coords: np.ndarray) -> _Areas:
    """Which map polygons hold each footprint corner and the centre (strictly inside, as NAVSIM)."""
    n, s = states.shape[:2]
    tokens, layer_list, geoms = scene.map_layers(t)
    layers = np.array(layer_list)
    inside = np.zeros((n * s * 5, len(geoms)), bool)
    inside[points_in(geoms, coords.reshape(-1, 2))] = True
    inside = inside.reshape(n, s, 5, -1)
    corners, centre_in = inside[:, :, :4], inside[:, :, 4]
    lane = layers == "LANE"
    route = set(scene.route_lanes(t))
    on_route = lane & np.isin(np.array(tokens, dtype=object), list(route))
    per_lane = corners[..., lane].sum(axis=2)  # (N, S, L) corners in each lane
    multiple = ((per_lane > 0).sum(-1) > 1) & (per_lane != 4).all(-1)
    nondrivable = (
        corners[..., np.isin(layers, ["ROADBLOCK", "INTERSECTION", "DRIVABLE_AREA"])].any(-1).sum(-1) < 4
    )
    oncoming = ~centre_in[..., on_route].any(-1)
    inter = layers == "INTERSECTION"
    centre_inter = centre_in[..., inter].any(-1)
    rear_inter = np.zeros((n, s), bool)
    rear_inter.reshape(-1)[points_in(geoms[inter], states[..., :2])[0]] = True
    return _Areas(multiple, nondrivable, np.asarray(oncoming), np.asarray(centre_inter), rear_inter)


def _no_collision(states, coords, centre, speed, agents: _Agents, areas: _Areas) -> np.ndarray:
    """NC ``(N,)``: 0 for an at-fault collision with an agent, 0.5 with a static object."""
    n, s = states.shape[:2]
    nc = np.ones(n)
    if not agents.xy.shape[1]:
        return nc
    spans = areas.spans
    hit = _hits(centre, states[..., 2], agents, np.arange(s))
    pn, a = np.nonzero(hit.any(1))
    i = np.argmax(hit, axis=1)[pn, a]  # the first contact with each track decides
    moving = speed[pn, i] > STOPPED_COLLISION  # a stopped ego is never at fault
    behind = _angle_to(states[pn, i], agents.xy[i, a]) > np.deg2rad(150)
    front = shapely.intersects(shapely.linestrings(coords[pn, i][:, [0, 3]]), agents.polygons(i, a))
    active = ~behind & (front | spans[pn, i])  # front contact, or lateral while spanning lanes
    fault = moving & (agents.stopped[a] | active)
    for p_, v in zip(pn[fault], np.where(agents.dynamic[a[fault]], 0.0, 0.5)):
        nc[p_] = min(nc[p_], v)
    return nc


def _drivable_area_compliance(areas: _Areas) -> np.ndarray:
    """DAC ``(N,)``: 0 if the ego is off the drivable area at any step."""
    return np.where(areas.nondrivable.any(1), 0.0, 1.0)


def _driving_direction_compliance(centre: np.ndarray, areas: _Areas) -> np.ndarray:
    """DDC ``(N,)``: the worst rolling 1 s of distance driven off the route (outside
    intersections): 1 under 2 m, 0.5 under 6 m, else 0."""
    n, s = centre.shape[:2]
    moved = np.zeros((n, s))
    moved[:, 1:] = np.linalg.norm(np.diff(centre, axis=1), axis=-1)
    moved = np.where(areas.oncoming & ~areas.centre_inter, moved, 0.0)
    csum = np.concatenate([np.zeros((n, 1)), np.cumsum(moved, axis=1)], axis=1)
    lo = np.maximum(np.arange(s) - DDC_HORIZON, 0)
    worst = (csum[:, 1:] - csum[:, lo]).max(1)
    return np.where(worst < 2.0, 1.0, np.where(worst < 6.0, 0.5, 0.0))


def _time_to_collision(states, centre, speed, agents: _Agents, areas: _Areas) -> np.ndarray:
    """TTC ``(N,)``: 0 where the ego, projected ahead at its speed, would hit a track it is at
    fault for within 1 s."""
    n, s = states.shape[:2]
    ttc = np.ones(n)
    if not agents.xy.shape[1]:
        return ttc
    # every (step, projection) pair in NAVSIM's order (time outer, projection inner); the
    # first contact with each track decides, later ones are ignored
    base = np.repeat(np.arange(s - TTC_STEPS.max()), len(TTC_STEPS))
    ahead = np.tile(TTC_STEPS, s - TTC_STEPS.max())
    h = states[:, base, 2]
    shift = (speed[:, base] * ahead * DT)[..., None] * np.stack([np.cos(h), np.sin(h)], -1)
    hit = _hits(centre[:, base] + shift, h, agents, base + ahead)
    hit &= (speed[:, base] >= STOPPED_TTC)[..., None]
    pn, a = np.nonzero(hit.any(1))
    col = np.argmax(hit, axis=1)[pn, a]
    ti = base[col]
    ang = _angle_to(states[pn, ti], agents.xy[ti + ahead[col], a])
    near_side = areas.spans[pn, ti] | areas.rear_inter[pn, ti]
    fault = (ang < np.deg2rad(30)) | (near_side & ~(ang > np.deg2rad(150)))
    ttc[pn[fault]] = 0.0
    return ttc


def _progress_and_lane_keeping(scene: Scene, t: int, centre: np.ndarray, areas: _Areas):
    """The raw progress ``(N,)`` along the route centre line (m, ≥ 0) and LK ``(N,)``: 0 where
    the centre stays over 0.5 m off that line for :data:`LK_STEPS` steps (steps in an
    intersection neither count nor reset)."""
    n, s = centre.shape[:2]
    line = shapely.LineString(scene.centerline(t)[:, :2])
    ends = shapely.points(centre[:, [0, -1]].reshape(-1, 2))
    proj = shapely.line_locate_point(line, ends).reshape(n, 2)
    progress = np.clip(proj[:, 1] - proj[:, 0], 0, None)
    off = shapely.distance(line, shapely.points(centre.reshape(-1, 2))).reshape(n, s) > 0.5
    run = np.zeros(n)
    longest = np.zeros(n)
    for j in range(s):
        run = np.where(areas.centre_inter[:, j], run, np.where(off[:, j], run + 1, 0))
        longest = np.maximum(longest, run)
    return progress, np.where(longest >= LK_STEPS, 0.0, 1.0)


def _history_comfort(scene: Scene, t: int, states: np.ndarray) -> np.ndarray:
    """HC ``(N,)``: the comfort of the logged past states followed by each proposal's."""
    n = len(states)
    past = scene.ego_states[t - 15 : t - 15 + HISTORY_STEPS].copy()
    past[:, 9:] = 0.0  # nuPlan's interpolated past states carry no angular velocity / acceleration
    return is_comfortable(np.concatenate([np.broadcast_to(past, (n,) + past.shape), states], axis=1))


def score_states(scene: Scene, t: int, states: np.ndarray) -> dict[str, np.ndarray]:
    """NAVSIM's sub-scores ``(N,)`` of world-frame rear-axle ``states (N, 41, 11)`` at scene
    time ``t``: nc, dac, ddc, tlc, ttc, lk, c, hc and the raw ``progress`` (m, ≥ 0) — one
    function per metric, as NAVSIM's ``PDMScorer`` has one ``_calculate_*`` each."""
    n, s = states.shape[:2]
    coords = ego_coords(states)
    centre = coords[..., 4, :]
    speed = np.hypot(states[..., 3], states[..., 4])
    areas = _ego_areas(scene, t, states, coords)
    agents = _Agents.of(scene, t, s).within(centre, margin=PACIFICA.length + 10.0 + 0.9 * speed.max())
    progress, lk = _progress_and_lane_keeping(scene, t, centre, areas)
    return {
        "nc": _no_collision(states, coords, centre, speed, agents, areas),
        "dac": _drivable_area_compliance(areas),
        "ddc": _driving_direction_compliance(centre, areas),
        "tlc": np.ones(n),
        "ttc": _time_to_collision(states, centre, speed, agents, areas),
        "lk": lk,
        "c": is_comfortable(states),
        "hc": _history_comfort(scene, t, states),
        "progress": progress,
    }


def aggregate(sub: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Add ``ep`` (v1 masking), ``ec`` (NaN), ``pdms`` and ``epdms`` to the sub-scores of a
    reference (index 0) and its proposals."""
    ep1 = pairwise_progress(sub["progress"], sub["nc"] * sub["dac"])
    ep2 = pairwise_progress(sub["progress"], sub["nc"] * sub["dac"] * sub["ddc"] * sub["tlc"])
    ec = np.full(len(ep1), np.nan)
    out = dict(sub, ep=ep1, ec=ec)
    out["pdms"] = pdm_score(sub["nc"], sub["dac"], ep1, sub["ttc"], sub["c"])
    out["epdms"] = epdm_score(
        sub["nc"], sub["dac"], sub["ddc"], sub["tlc"], ep2, sub["ttc"], sub["lk"], sub["hc"], ec
    )
    return out


class PDMEvaluator:
    """The built-in :class:`LabelProvider` for :class:`Scene` objects (see the module text)."""

    version = VERSION

    def __init__(self, scenes: Sequence[Scene] | Mapping[str, Scene]) -> None:
        items = scenes.values() if isinstance(scenes, Mapping) else scenes
        self.scenes = {s.name: s for s in items}
        if not self.scenes:
            raise ConfigError("PDMEvaluator needs at least one scene")

    def label(self, scene_time: Sequence[tuple[str, int]], candidates: np.ndarray) -> Labels:
        """Sub-scores ``(B, K)`` of ``candidates (B, K, 8, 3)`` (rear-axle frame of each scene
        time) for ``scene_time`` = B pairs ``(scene name, time index)``."""
        cand = check_candidates(scene_time, candidates)
        rows = [self.label_one(*self.scene_time(st), cand[i]) for i, st in enumerate(scene_time)]
        return Labels(**{f: np.stack([r[f] for r in rows]).astype(np.float32) for f in FIELDS})

    def scene_time(self, st) -> tuple[Scene, int]:
        return resolve_scene_time(self.scenes, st)

    def human(self, scene: Scene, t: int) -> np.ndarray:
        """The logged future ``(8, 3)`` in the rear-axle frame of ``t``."""
        return scene.window(t)[1]

    def label_one(self, scene: Scene, t: int, cand: np.ndarray) -> dict[str, np.ndarray]:
        """Sub-scores ``(K,)`` of ``cand (K, 8, 3)``; the human, scored beside them as the
        reference proposal, under ``"_human"``."""
        allc = np.concatenate([self.human(scene, t)[None].astype(np.float64), np.asarray(cand, np.float64)])
        local = simulate(reference(allc), scene.local_state(t))
        states = local.copy()
        states[..., :3] = scene.to_world(t, local[..., :3])
        out = aggregate(score_states(scene, t, states))
        return {f: out[f][1:] for f in FIELDS} | {"_human": {f: out[f][0] for f in FIELDS}}  # type: ignore[return-value]


def check_candidates(scene_time: Sequence, candidates: np.ndarray) -> np.ndarray:
    cand = np.asarray(candidates)
    if cand.ndim != 4 or cand.shape[2:] != (8, 3):
        raise ShapeError(f"candidates must be (B, K, 8, 3), got {cand.shape}")
    if len(scene_time) != len(cand):
        raise ShapeError(f"{len(scene_time)} scene times for {len(cand)} candidate sets")
    if not np.isfinite(cand).all():
        raise ShapeError("candidates hold NaN or infinite values")
    return cand


def resolve_scene_time(scenes: Mapping[str, Scene], st) -> tuple[Scene, int]:
    name, t = st
    if name not in scenes:
        raise ConfigError(f"unknown scene {name!r}; have {sorted(scenes)}")
    scene = scenes[name]
    t = int(t)
    if not 15 <= t < scene.n_steps - 40:
        raise ConfigError(
            f"time index {t} of scene {name!r} has no 1.5 s of logged history and 4 s of logged "
            f"future (15..{scene.n_steps - 41})"
        )
    return scene, t


__all__ = ["FIELDS", "HZ", "VERSION", "Labels", "PDMEvaluator", "epdm_score", "pdm_score"]
