"""NAVSIM's own scorer on trajmem scenes: a :class:`LabelProvider` that runs NAVSIM's
``PDMSimulator`` and ``PDMScorer`` (v2.2) on inputs built from a :class:`~.scene.Scene`, with no
nuPlan map files and no metric cache.

Per scene time, all candidates in one batch: the logged human future is proposal 0 (it stands in
for the PDM-Closed reference planner, which needs a nuPlan map), every candidate (rear-axle frame
of ``t``, 8 poses at 0.5 s) goes through NAVSIM's own ``transform_trajectory`` and
``get_trajectory_as_array`` (10 Hz states from the current ego state), then NAVSIM's
``PDMSimulator`` (LQR + kinematic bicycle) and one ``PDMScorer.score_proposals`` call on

- ``PDMDrivableMap``: the scene's map layers (lane polygons as ``LANE`` and ``ROADBLOCK``, closed
  road boundaries as ``DRIVABLE_AREA``, :meth:`Scene.map_layers`);
- ``PDMPath``: the route centre line (:meth:`Scene.centerline`), and the route lane ids
  (:meth:`Scene.route_lanes`);
- ``PDMObservation``: the logged agents at 10 Hz (non-reactive replay) as nuPlan ``Agent`` /
  ``StaticObject`` boxes, built as NAVSIM's metric cache builds it (no traffic lights);
- ego states at the rear axle of nuPlan's Pacifica from the logged ego, and the logged past
  1.5 s as the human past trajectory (history comfort).

``score_proposals`` normalises ego progress by the best of all its proposals; NAVSIM scores one
submission beside one reference, so EP is recomputed pairwise against proposal 0 from the
scorer's raw progress and multiplicative metrics. v1 PDMS takes C from NAVSIM's
``ego_is_comfortable`` on the simulated states (v1's comfort term); EPDMS takes NAVSIM's own
aggregate with EC absent (its weight dropped, as NAVSIM's ``compute_final_scores`` does for a
first frame). Labels carry ``version = "navsim-2.2-pdm"``.

Needs NAVSIM and nuPlan-devkit importable (``pip install`` them from their own instructions, or
put their sources on ``PYTHONPATH``; the ``navsim`` extra lists what trajmem needs beside them).
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Mapping, Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np

from trajmem.errors import ConfigError

from ..scene.scene import AGENT_TYPES, Scene
from .pdm import FIELDS, Labels, aggregate, check_candidates, resolve_scene_time

VERSION = "navsim-2.2-pdm"
_MISSING = (
    "NavsimScorer needs NAVSIM (v2.2, https://github.com/autonomousvision/navsim) and nuPlan-devkit "
    "importable: install them from their own instructions (or put their sources on PYTHONPATH), "
    "or use the built-in trajmem_models.labels.PDMEvaluator"
)
_TYPES = {"VEHICLE": "VEHICLE", "PEDESTRIAN": "PEDESTRIAN", "CYCLIST": "BICYCLE"}
_STATIC = {"TRAFFIC_CONE": "TRAFFIC_CONE", "TRAFFIC_BARRIER": "BARRIER"}


def navsim_available() -> bool:
    """True when NAVSIM's scorer and nuPlan-devkit import."""
    try:
        import navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer  # noqa: F401
        import nuplan.common.actor_state.ego_state  # noqa: F401
    except ImportError:
        return False
    return True


_NAMES = {
    "navsim.common.dataclasses": ["Trajectory"],
    "navsim.evaluate.pdm_score": ["get_trajectory_as_array", "transform_trajectory"],
    "navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation": ["PDMObservation"],
    "navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map": ["PDMDrivableMap"],
    "navsim.planning.simulation.planner.pdm_planner.scoring.pdm_comfort_metrics": ["ego_is_comfortable"],
    "navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer": ["PDMScorer", "PDMScorerConfig"],
    "navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator": ["PDMSimulator"],
    "navsim.planning.simulation.planner.pdm_planner.utils.pdm_path": ["PDMPath"],
    "nuplan.common.actor_state.agent": ["Agent"],
    "nuplan.common.actor_state.ego_state": ["EgoState"],
    "nuplan.common.actor_state.oriented_box": ["OrientedBox"],
    "nuplan.common.actor_state.scene_object": ["SceneObjectMetadata"],
    "nuplan.common.actor_state.state_representation": ["StateSE2", "StateVector2D", "TimePoint"],
    "nuplan.common.actor_state.static_object": ["StaticObject"],
    "nuplan.common.actor_state.tracked_objects": ["TrackedObjects"],
    "nuplan.common.actor_state.tracked_objects_types": ["TrackedObjectType"],
    "nuplan.common.actor_state.vehicle_parameters": ["get_pacifica_parameters"],
    "nuplan.common.maps.maps_datatypes": ["SemanticMapLayer"],
    "nuplan.planning.simulation.observation.observation_type": ["DetectionsTracks"],
    "nuplan.planning.simulation.trajectory.interpolated_trajectory": ["InterpolatedTrajectory"],
    "nuplan.planning.simulation.trajectory.trajectory_sampling": ["TrajectorySampling"],
}


def navsim_names() -> SimpleNamespace:
    """The NAVSIM and nuPlan classes the scorer uses (a clear :class:`ConfigError` without them)."""
    try:
        mods = {m: importlib.import_module(m) for m in _NAMES}
    except ImportError as exc:
        raise ConfigError(f"{_MISSING} ({exc})") from None
    return SimpleNamespace(**{n: getattr(mods[m], n) for m, names in _NAMES.items() for n in names})


class NavsimScorer:
    """NAVSIM's ``PDMSimulator`` + ``PDMScorer`` as a :class:`LabelProvider` for
    :class:`Scene` objects (see the module text). ``config``: a NAVSIM ``PDMScorerConfig``."""

    version = VERSION

    def __init__(self, scenes: Sequence[Scene] | Mapping[str, Scene], *, config: Any = None) -> None:
        self.nv = navsim_names()
        items = scenes.values() if isinstance(scenes, Mapping) else scenes
        self.scenes = {s.name: s for s in items}
        if not self.scenes:
            raise ConfigError("NavsimScorer needs at least one scene")
        nv = self.nv
        self.sampling = nv.TrajectorySampling(num_poses=40, interval_length=0.1)
        self.vehicle = nv.get_pacifica_parameters()
        self.simulator = nv.PDMSimulator(self.sampling)
        self.scorer = nv.PDMScorer(self.sampling, config or nv.PDMScorerConfig(), self.vehicle)

    # -- LabelProvider ------------------------------------------------------------------------
    def label(self, scene_time: Sequence[tuple[str, int]], candidates: np.ndarray) -> Labels:
        """Sub-scores ``(B, K)`` of ``candidates (B, K, 8, 3)`` (rear-axle frame of each scene
        time) for ``scene_time`` = B pairs ``(scene name, time index)``."""
        cand = check_candidates(scene_time, candidates)
        rows = [
            self.label_one(*resolve_scene_time(self.scenes, st), cand[i]) for i, st in enumerate(scene_time)
        ]
        return Labels(**{f: np.stack([r[f] for r in rows]).astype(np.float32) for f in FIELDS})

    def label_one(self, scene: Scene, t: int, cand: np.ndarray) -> dict[str, Any]:
        """Sub-scores ``(K,)`` of ``cand (K, 8, 3)``; the human (the reference) under ``"_human"``."""
        sub = self.score(scene, t, np.concatenate([scene.window(t)[1][None], np.asarray(cand, np.float32)]))
        out = aggregate(sub)
        return {f: out[f][1:] for f in FIELDS} | {"_human": {f: out[f][0] for f in FIELDS}}

    # -- NAVSIM inputs ------------------------------------------------------------------------
    def ego_state(self, scene: Scene, i: int) -> Any:
        """nuPlan ``EgoState`` of the logged ego at time index ``i`` (rear axle, Pacifica)."""
        nv, s = self.nv, scene.ego_states[i]
        return nv.EgoState.build_from_rear_axle(
            rear_axle_pose=nv.StateSE2(*s[:3]),
            rear_axle_velocity_2d=nv.StateVector2D(s[3], s[4]),
            rear_axle_acceleration_2d=nv.StateVector2D(s[5], s[6]),
            tire_steering_angle=s[7],
            time_point=nv.TimePoint(int(round(scene.ts[i] * 1e6))),
            vehicle_parameters=self.vehicle,
            angular_vel=s[9],
            angular_accel=s[10],
            tire_steering_rate=s[8],
        )

    def drivable_map(self, scene: Scene, t: int) -> Any:
        tokens, layers, geoms = scene.map_layers(t)
        nv = self.nv
        return nv.PDMDrivableMap(tokens, [nv.SemanticMapLayer[layer] for layer in layers], geoms)

    def centerline(self, scene: Scene, t: int) -> Any:
        return self.nv.PDMPath([self.nv.StateSE2(*p) for p in scene.centerline(t)])

    def detections(self, scene: Scene, t: int) -> list[Any]:
        """``DetectionsTracks`` of the logged agents at ``t … t + 4 s`` (10 Hz)."""
        nv = self.nv
        near = scene.near_agents(t)
        out = []
        for i in range(t, t + self.sampling.num_poses + 1):
            objs = []
            for a in near:
                x, y, h, vx, vy, length, width = scene.agents[a, i]
                if not np.isfinite(x):
                    continue
                kind = str(scene.agent_type[a])
                box = nv.OrientedBox(nv.StateSE2(x, y, h), length, width, 1.5)
                meta = nv.SceneObjectMetadata(int(round(scene.ts[i] * 1e6)), f"{a}_{i}", int(a), f"track_{a}")
                if kind in AGENT_TYPES:
                    otype = nv.TrackedObjectType[_TYPES[kind]]
                    objs.append(
                        nv.Agent(otype, box, nv.StateVector2D(np.nan_to_num(vx), np.nan_to_num(vy)), meta)
                    )
                else:
                    objs.append(
                        nv.StaticObject(nv.TrackedObjectType[_STATIC.get(kind, "GENERIC_OBJECT")], box, meta)
                    )
            out.append(nv.DetectionsTracks(nv.TrackedObjects(objs)))
        return out

    def observation(self, scene: Scene, t: int) -> Any:
        """``PDMObservation`` as NAVSIM's metric cache builds it (10 Hz, no traffic lights)."""
        nv = self.nv
        obs = nv.PDMObservation(self.sampling, self.sampling, 100.0, observation_sample_res=1,
                                extend_observation_for_ttc=False)  # fmt: skip
        tracks = self.detections(scene, t)
        obs.update_detections_tracks(tracks, [[] for _ in tracks], {}, compute_traffic_light_data=True)
        return obs

    def past_trajectory(self, scene: Scene, t: int) -> Any:
        """The logged past 1.5 s (10 Hz, ending at ``t``) as nuPlan's ``InterpolatedTrajectory``."""
        return self.nv.InterpolatedTrajectory([self.ego_state(scene, i) for i in range(t - 15, t + 1)])

    def proposal_states(self, ego: Any, proposals: np.ndarray) -> np.ndarray:
        """``(N, 41, 11)`` NAVSIM states of ``proposals (N, 8, 3)`` (rear-axle frame of the
        ``EgoState`` ``ego``) before simulation."""
        nv = self.nv
        out = []
        for p in proposals:
            traj = nv.transform_trajectory(nv.Trajectory(np.asarray(p, np.float32)), ego)
            out.append(nv.get_trajectory_as_array(traj, self.sampling, ego.time_point))
        return np.stack(out)

    def score(self, scene: Scene, t: int, proposals: np.ndarray) -> dict[str, np.ndarray]:
        """Raw sub-scores ``(N,)`` of ``proposals (N, 8, 3)`` in one ``score_proposals`` call:
        nc, dac, ddc, tlc, ttc, lk, hc (NAVSIM's), c (NAVSIM's comfort on the simulated states)
        and the raw progress (m)."""
        nv = self.nv
        ego = self.ego_state(scene, t)
        simulated = self.simulator.simulate_proposals(self.proposal_states(ego, proposals), ego)
        with warnings.catch_warnings():  # NAVSIM 2.2 calls shapely.vectorized, deprecated in 2.1
            warnings.filterwarnings("ignore", "The 'shapely.vectorized", DeprecationWarning)
            results = self.scorer.score_proposals(
                simulated,
                self.observation(scene, t),
                self.centerline(scene, t),
                scene.route_lanes(t),
                self.drivable_map(scene, t),
                human_past_trajectory=self.past_trajectory(scene, t),
            )
        df = [r.iloc[0] for r in results]

        def col(name):
            return np.array([float(r[name]) for r in df])

        time_s = np.arange(simulated.shape[1]) * self.sampling.interval_length
        # the scorer normalises progress across all its proposals; NAVSIM pairs each submission
        # with one reference, so EP is recomputed from the raw progress (``aggregate``)
        progress = np.asarray(self.scorer._progress_raw, np.float64).copy()
        return {
            "nc": col("no_at_fault_collisions"),
            "dac": col("drivable_area_compliance"),
            "ddc": col("driving_direction_compliance"),
            "tlc": col("traffic_light_compliance"),
            "ttc": col("time_to_collision_within_bound"),
            "lk": col("lane_keeping"),
            "hc": col("history_comfort"),
            "c": nv.ego_is_comfortable(simulated, time_s, self.vehicle).all(-1).astype(np.float64),
            "progress": progress,
        }
