"""Closed-loop driving in highway-env: a planner controls the ego, the other drivers react.

NAVSIM scores one plan per scene time against replayed agents. Here the planner drives: every
``replan_s`` (0.5 s) it gets the ego's history (4 poses at t−1.5 … t, rear-axle ego frame) and
speed and returns a trajectory ``(8, 3)`` in that frame; NAVSIM's tracker (the LQR + kinematic
bicycle model of :mod:`trajmem_models.dynamics.tracker`) follows it from the ego's current state
at 10 Hz until the next plan, and highway-env's IDM/MOBIL drivers react to where the ego really
is. ``driver="idm"`` lets highway-env's own IDM/MOBIL model drive the ego instead: the
reference. A driver with ``uses_scene = True`` (:class:`SceneRetrievalDriver`: the full planner,
scene tokens for the intent predictor, the scorer and the gate) also gets the scene as it is so
far — a :class:`~trajmem_models.labels.Scene` of every vehicle's states up to now and the road's
lanes, lane polygons and boundaries — and the time index of now.

Reported per episode (:class:`Episode`): distance driven, collisions (highway-env's own
collision test; an episode ends at the first), collisions per km, time off the road
(highway-env's ``on_road``), the share of plans its tracked execution found uncomfortable
(NAVSIM's comfort bounds), completion: the share of the planned duration driven before a
collision, and, where highway-env plans a route (intersection, roundabout), route completion:
how far along the route the ego got (the longest progress along its lanes while on them) over
the route's length from the start.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from trajmem.errors import ConfigError

from ..dynamics.comfort import is_comfortable
from ..dynamics.tracker import N_STATE, reference, simulate
from ..scene.scene import HZ
from ..scene.vehicle import PACIFICA
from .highway import ENVS, _boundaries, _lanes, _state, config_for, make_environment
from .route import _rear_axle, _route_lane, _to_local, route_command

#: How far beyond the vehicles' starting positions the live scene's lanes reach (m).
LIVE_MAP_MARGIN = 600.0


class Driver(Protocol):
    """Anything that plans: ``plan(history (4, 3), speed m/s) -> (8, 3)`` rear-axle ego frame."""

    def plan(self, history: np.ndarray, speed: float) -> np.ndarray: ...


@dataclass
class Episode:
    env: str
    seed: int
    driver: str
    seconds: float
    distance_m: float
    collisions: int
    offroad_s: float
    uncomfortable_plans: float
    completed: float
    frames: list[np.ndarray] = field(default_factory=list, repr=False)
    #: plans per route command ``[left, straight, right]``
    commands: list[int] = field(default_factory=lambda: [0, 0, 0])
    #: progress along the planned route over its length (``None`` without a route)
    route_completion: float | None = None
    #: the share of plans in which the planner's gate rejected every candidate and its fallback
    #: decided (``None`` for a driver that reports no plan, e.g. IDM or a plain callable)
    fallback_plans: float | None = None

    @property
    def collisions_per_km(self) -> float:
        return self.collisions / max(self.distance_m / 1000.0, 1e-9)

    def as_dict(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "seed": self.seed,
            "driver": self.driver,
            "seconds": self.seconds,
            "distance_m": self.distance_m,
            "collisions": self.collisions,
            "collisions_per_km": self.collisions_per_km,
            "offroad_s": self.offroad_s,
            "uncomfortable_plans": self.uncomfortable_plans,
            "completed": self.completed,
            "commands": list(self.commands),
            "route_completion": self.route_completion,
            "fallback_plans": self.fallback_plans,
        }


def _place(v: Any, pose: np.ndarray, speed: float) -> None:
    """Put highway-env's vehicle at the rear-axle ``pose`` (trajmem frame) with ``speed``."""
    d = PACIFICA.rear_axle_to_center
    x, y, h = pose
    v.position = np.array([x + d * np.cos(h), -(y + d * np.sin(h))])
    v.heading = -float(h)
    v.speed = float(speed)


class _RouteProgress:
    """Progress of a vehicle along a highway-env route: the length of the route's lanes before
    the one it is on plus its position on that one, counted from where it started."""

    def __init__(self, road: Any, vehicle: Any, route: list) -> None:
        self.road, self.route = road, [tuple(r) for r in route]
        lengths = [_route_lane(road, r, vehicle.lane_index[2]).length for r in self.route]
        self.before = np.concatenate([[0.0], np.cumsum(lengths)])
        self.start = self._at(vehicle)
        self.total = float(self.before[-1]) - (self.start or 0.0)
        self.best = 0.0

    def _at(self, vehicle: Any) -> float | None:
        here = vehicle.lane_index
        hits = [i for i, r in enumerate(self.route) if r[:2] == here[:2]]
        if not hits:
            return None
        s, _ = self.road.network.get_lane(here).local_coordinates(vehicle.position)
        return float(self.before[hits[0]]) + float(s)

    def update(self, vehicle: Any) -> None:
        at = self._at(vehicle)
        if at is not None and self.start is not None:
            self.best = max(self.best, at - self.start)

    @property
    def completion(self) -> float | None:
        if self.start is None or self.total <= 0:
            return None
        return float(min(1.0, self.best / self.total))


def _to_world(origin: np.ndarray, local: np.ndarray) -> np.ndarray:
    x0, y0, h0 = origin
    c, s = np.cos(h0), np.sin(h0)
    out = np.empty_like(local[..., :3])
    out[..., 0] = x0 + c * local[..., 0] - s * local[..., 1]
    out[..., 1] = y0 + s * local[..., 0] + c * local[..., 1]
    out[..., 2] = h0 + local[..., 2]
    return out


def drive(
    env: str,
    seed: int,
    driver: Driver | Callable[[np.ndarray, float], np.ndarray] | str,
    *,
    duration_s: float = 20.0,
    replan_s: float = 0.5,
    render: bool = False,
    name: str | None = None,
    road_seed: int | None = None,
    idm_period_s: float | None = None,
) -> Episode:
    """One closed-loop episode of scene ``seed`` of ``env`` (:data:`ENVS`) with ``driver``
    controlling the ego (highway-env's controlled vehicle); see the module docstring.
    ``render=True`` keeps a top-down frame per replan in :attr:`Episode.frames`; ``road_seed``
    drives on that procedural road (:mod:`.roads`) instead of the environment's own.
    ``idm_period_s`` (``driver="idm"`` only): the ego's IDM/MOBIL control period — its
    acceleration and steering computed every ``idm_period_s`` and held in between, as a learned
    planner's plan is followed until the next one; ``None``: IDM's native 0.1 s (every step)."""
    if env not in ENVS:
        raise ConfigError(f"unknown environment {env!r}: use one of {sorted(ENVS)}")
    steps_per_plan = _steps(replan_s, "replan_s")
    idm = isinstance(driver, str) and driver == "idm"
    if isinstance(driver, str) and not idm:
        raise ConfigError(f"the only driver named by a string is 'idm', got {driver!r}")
    if idm_period_s is not None and not idm:
        raise ConfigError(f"idm_period_s is IDM's control period; the driver is {driver!r}, not 'idm'")
    idm_steps = 1 if idm_period_s is None else _steps(idm_period_s, "idm_period_s")
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    cfg = config_for(env, seed, duration_s=duration_s)
    genv, _ = make_environment(cfg, road_seed, render_mode="rgb_array" if render else None)
    road = genv.unwrapped.road
    road.np_random = np.random.default_rng(int(seed))
    controlled = genv.unwrapped.vehicle
    route: list = []
    for i, v in enumerate(list(road.vehicles)):
        if v is controlled:
            route = list(getattr(v, "route", None) or [])
            ego = IDMVehicle.create_from(v) if idm else Vehicle(road, v.position, v.heading, v.speed)
            road.vehicles[i] = ego
        elif not isinstance(v, IDMVehicle):
            road.vehicles[i] = IDMVehicle.create_from(v)
    genv.unwrapped.vehicle = ego  # what highway-env renders centred
    from highway_env.vehicle.graphics import VehicleGraphics

    ego.color = VehicleGraphics.EGO_COLOR  # the driven ego in green, the others as highway-env draws them
    plan_fn: Any = None if idm else (driver.plan if hasattr(driver, "plan") else driver)
    live = None if idm or not getattr(driver, "uses_scene", False) else _LiveScene(env, seed, road, ego)
    uses_command = not idm and bool(getattr(driver, "uses_command", False))
    n = int(round(duration_s * HZ))
    dt = 1.0 / HZ
    pose = _rear_axle(ego)
    hist = [
        pose - k * dt * ego.speed * np.array([np.cos(pose[2]), np.sin(pose[2]), 0.0])
        for k in range(15, 0, -1)
    ]
    hist.append(pose)
    state = np.zeros(N_STATE)
    state[3] = ego.speed
    distance, collisions, offroad, plans, uncomfortable, frames = 0.0, 0, 0, 0, 0, []
    commands = [0, 0, 0]
    fell_back: int | None = None  # plans decided by the fallback, where the driver reports its plans
    progress = _RouteProgress(road, ego, route) if route else None
    executed = None
    step = 0
    while step < n:
        if plan_fn is not None:
            origin = hist[-1]
            past = _to_local(origin, np.array([hist[-16], hist[-11], hist[-6], hist[-1]]))
            command = route_command(road, ego, route)
            commands[command] += 1
            extra = {"command": command} if uses_command else {}
            if live is not None:
                scene_now, t_now = live.scene()
                traj = np.asarray(
                    plan_fn(past.astype(np.float32), float(state[3]), scene_now, t_now, **extra),
                    np.float64,
                )
            else:
                traj = np.asarray(plan_fn(past.astype(np.float32), float(state[3]), **extra), np.float64)
            if traj.shape != (8, 3) or not np.isfinite(traj).all():
                raise ConfigError(f"the driver must return a finite (8, 3) trajectory, got {traj.shape}")
            init = state.copy()
            init[:3] = 0.0
            tracked = simulate(reference(traj[None]), init)  # (1, 41, 11) in the plan's frame
            plans += 1
            uncomfortable += int(not bool(is_comfortable(tracked)[0]))
            fb = getattr(getattr(driver, "last_plan", None), "fell_back", None)  # a Plan's (1,)
            if fb is not None:
                fell_back = (fell_back or 0) + int(bool(np.asarray(fb).ravel()[0]))
            executed = (origin, tracked[0])
        if render:
            frames.append(genv.render())
        for j in range(1, steps_per_plan + 1):
            if step >= n:
                break
            before = _rear_axle(ego)
            if executed is not None:
                origin, tracked = executed
                world = _to_world(origin, tracked[j - 1, :3])
                _place(ego, world, tracked[j - 1, 3])
                ego.action = {"steering": 0.0, "acceleration": 0.0}
            if idm:
                for v in road.vehicles:  # the ego decides every idm_steps steps and holds its action
                    if v is not ego or step % idm_steps == 0:
                        v.act()
            else:
                for v in road.vehicles:
                    if v is not ego:  # the ego's motion comes from the tracked plan
                        v.act()
            road.step(dt)
            if executed is not None:
                _place(ego, _to_world(origin, tracked[j, :3]), tracked[j, 3])
                state = tracked[j].copy()
            else:
                state[3] = ego.speed
            pose = _rear_axle(ego)
            hist.append(pose)
            if live is not None:
                live.record(road, ego)
            distance += float(np.hypot(*(pose[:2] - before[:2])))
            offroad += int(not ego.on_road)
            if progress is not None:
                progress.update(ego)
            step += 1
            if ego.crashed:
                collisions = 1
                break
        if collisions:
            break
    genv.close()
    return Episode(
        env=env,
        seed=int(seed),
        driver=name or ("idm" if idm else type(driver).__name__),
        seconds=step * dt,
        distance_m=distance,
        collisions=collisions,
        offroad_s=offroad * dt,
        uncomfortable_plans=uncomfortable / plans if plans else 0.0,
        completed=step / n,
        frames=frames,
        commands=commands,
        route_completion=None if progress is None else progress.completion,
        fallback_plans=None if fell_back is None or not plans else fell_back / plans,
    )


def _steps(seconds: object, name: str) -> int:
    """``seconds`` as a whole number of 10 Hz steps (at least one), or a :class:`ConfigError`."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not np.isfinite(seconds):
        raise ConfigError(f"{name} must be a number of seconds, got {seconds!r}")
    steps = int(round(float(seconds) * HZ))
    if steps < 1 or abs(steps / HZ - float(seconds)) > 1e-6:
        raise ConfigError(f"{name} must be a whole number of 10 Hz steps (0.1, 0.2, ... s), got {seconds!r}")
    return steps


def _check_command(command: int | None) -> int | None:
    if command is not None and (isinstance(command, bool) or command not in (0, 1, 2)):
        raise ConfigError(
            f"command must be 0 (left), 1 (straight), 2 (right) or None (the route's), got {command!r}"
        )
    return command


class RetrievalDriver:
    """A :class:`Driver` from a query producer and a memory (and optionally a scorer and a
    gate): every plan is a search of the memory (``trajmem_models.planner.RetrievalPlanner``).
    ``command``: NAVSIM's driving command (0 left, 1 straight, 2 right) for every plan, or
    ``None`` (default) for the route's (:func:`route_command`)."""

    uses_command = True

    def __init__(
        self,
        planner: Any,
        context: Callable[[np.ndarray, float], Any] | None = None,
        command: int | None = None,
    ) -> None:
        self.planner = planner
        self.context = context
        self.command = _check_command(command)
        #: the planner's last :class:`~trajmem_models.planner.Plan` (``None`` before the first)
        self.last_plan: Any = None

    def plan(self, history: np.ndarray, speed: float, command: int = 1) -> np.ndarray:
        from types import SimpleNamespace

        cmd = command if self.command is None else self.command
        batch = SimpleNamespace(  # what the producers read: history, speed, command, (no) scene tokens
            history=history[None].astype(np.float32),
            speed=np.array([speed], np.float32),
            command=np.array([cmd]),
            scene=None,
            history_keep=None,
        )
        ctx = None if self.context is None else self.context(history, speed)
        self.last_plan = self.planner.plan(batch, ctx)
        return self.last_plan.trajectory[0]


class _LiveScene:
    """The scene of a closed-loop episode so far: every vehicle's state at each 10 Hz step
    (trajmem's frame, box centres), the road's lanes and boundaries sampled once at the start
    (within :data:`LIVE_MAP_MARGIN` of the vehicles). The ego's history before the episode is
    its starting state extrapolated backwards at constant speed, as :func:`drive` does."""

    def __init__(self, env: str, seed: int, road: Any, ego: Any) -> None:
        xy = np.array([v.position for v in road.vehicles], np.float64)
        m = LIVE_MAP_MARGIN
        lanes, polys = _lanes(
            road, xy[:, 0].min() - m, xy[:, 0].max() + m, xy[:, 1].min() - m, xy[:, 1].max() + m
        )
        self.name = f"{env}-{int(seed):06d}-live"  # a live name: never a cached scene's
        self.lanes, self.polys, self.bounds = lanes, polys, _boundaries(polys)
        self.ego_id = id(ego)
        start = np.array(_state(ego))
        back = [start.copy() for _ in range(15)]
        for k, st in enumerate(back):  # 1.5 s of history at the starting speed
            dt = (15 - k) / HZ
            st[0] -= dt * start[3]
            st[1] -= dt * start[4]
        self.ego: list[np.ndarray] = [*back]
        self.tracks: dict[int, list[np.ndarray]] = {}
        self.record(road, ego)

    def record(self, road: Any, ego: Any) -> None:
        """Append the current step (call after every ``road.step``)."""
        t = len(self.ego)
        self.ego.append(np.array(_state(ego)))
        for v in road.vehicles:
            if v is ego:
                continue
            track = self.tracks.setdefault(id(v), [np.full(7, np.nan)] * t)
            track.append(np.array(_state(v)))
        for track in self.tracks.values():  # vehicles gone from the road: unobserved from now
            if len(track) < t + 1:
                track.append(np.full(7, np.nan))

    def scene(self) -> tuple[Any, int]:
        """``(Scene so far, index of now)``."""
        from ..scene.scene import Scene

        n = len(self.ego)
        agents = (
            np.stack([np.stack(tr[:n]) for tr in self.tracks.values()])
            if self.tracks
            else np.zeros((0, n, 7))
        )
        sc = Scene(
            name=self.name,
            ts=np.arange(n) / HZ,
            ego=np.stack(self.ego),
            agents=agents,
            agent_type=np.array(["VEHICLE"] * len(agents)),
            lanes=self.lanes,
            lane_polygons=self.polys,
            boundaries=self.bounds,
        )
        return sc, n - 1


class SceneRetrievalDriver:
    """The full planner in closed loop: each plan featurizes the live scene with the vector
    scene encoder (:mod:`trajmem_models.vector_scene`) the models were trained with, gives the
    tokens to the query producer (an intent predictor that uses scene tokens) and to the scorer
    and gate (``SelectionContext``), and returns the planner's choice. ``command`` as for
    :class:`RetrievalDriver` (default: the route's). ``safety=True`` hands the planner's gate
    the live agents as well (``SelectionContext.safety``): the planner's gate is then a
    :class:`~trajmem_models.safety.SafetyFilter` (around the learned gate), which rejects every
    candidate whose tracked rollout meets a constant-velocity forecast of them.
    ``scene_encoder=None``: a planner that reads no scene tokens (a producer that ignores them,
    no scorer, no learned gate — constant-velocity retrieval behind the safety filter); each
    plan then hands the planner the safety context alone and needs no torch."""

    uses_scene = True
    uses_command = True

    def __init__(
        self, planner: Any, scene_encoder: Any, command: int | None = None, *, safety: bool = False
    ) -> None:
        self.planner, self.scene_encoder, self.command = planner, scene_encoder, _check_command(command)
        self.safety = bool(safety)
        #: the planner's last :class:`~trajmem_models.planner.Plan` (``None`` before the first)
        self.last_plan: Any = None
        gate = getattr(planner, "gate", None)
        if self.safety and type(gate).__name__ != "SafetyFilter":
            raise ConfigError(
                "safety=True needs a planner whose gate is a SafetyFilter (trajmem_models.safety)"
            )
        if scene_encoder is None:
            learned_gate = getattr(gate, "gate", None) if self.safety else gate
            readers = [
                n
                for n, v in (("scorer", getattr(planner, "scorer", None)), ("learned gate", learned_gate))
                if v is not None
            ]
            if readers:
                raise ConfigError(
                    f"scene_encoder=None leaves no scene tokens, but the planner's {' and '.join(readers)} "
                    "read them: pass the vector scene encoder the models were trained with"
                )

    def plan(self, history: np.ndarray, speed: float, scene: Any, t: int, command: int = 1) -> np.ndarray:
        from types import SimpleNamespace

        cmd = command if self.command is None else self.command
        batch = SimpleNamespace(
            history=history[None].astype(np.float32),
            speed=np.array([speed], np.float32),
            command=np.array([cmd]),
            scene=None,
            history_keep=None,
        )
        safety = self._safety(speed, scene, t)
        if self.scene_encoder is None:
            self.last_plan = self.planner.plan(batch, safety)
            return self.last_plan.trajectory[0]
        import torch

        from ..scorer import SelectionContext
        from ..vector_scene import featurize

        agents, lanes = featurize(scene, int(t), self.scene_encoder.cfg)
        with torch.no_grad():
            tok = self.scene_encoder(torch.as_tensor(agents[None]), torch.as_tensor(lanes[None]))
        batch.scene = tok.numpy()
        from ..scorer.geometry import GeometryContext

        ctx = SelectionContext(
            speed=torch.tensor([speed], dtype=torch.float32),
            command=torch.tensor([cmd]),
            scene=tok,
            safety=safety,
            geometry=GeometryContext.of(scene, [int(t)]),  # read by a scorer with geometry=True
        )
        self.last_plan = self.planner.plan(batch, ctx)
        return self.last_plan.trajectory[0]

    def _safety(self, speed: float, scene: Any, t: int) -> Any:
        """The live agents as the safety filter's context, or None without ``safety``."""
        if not self.safety:
            return None
        from ..safety import SafetyContext, scene_agents

        return SafetyContext(speed=np.array([speed]), agents=[scene_agents(scene, int(t))])
