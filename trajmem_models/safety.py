"""A safety filter for the selection: reject candidates whose tracked rollout collides with a
constant-velocity forecast of the live agents (as PDM-Closed checks its proposals against its
forecasts) before the scorer chooses.

Beyond the paper: its planner has no such filter, and stays a row of its own. Everything is in
the ego's rear-axle frame at the current time (docs/conventions.md): the candidates are tracked
from the current ego state at 10 Hz (:func:`trajmem_models.dynamics.tracker.simulate`, NAVSIM's
tracker), the agents move on at their current velocity and heading, and the footprints are the
ego vehicle's (nuPlan's Pacifica) and each agent's box, tested with the separating-axis test the
built-in evaluator uses for NC. A :class:`SafetyFilter` is a :class:`trajmem.Gate` (failure
probability 0.99–1 for a colliding candidate, lower the later it first touches an agent; 0
otherwise), so :func:`trajmem.select` applies it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from trajmem.errors import ConfigError, ShapeError

from .dynamics.tracker import DT, initial_state, reference, simulate
from .labels.pdm import boxes_overlap
from .scene.vehicle import PACIFICA

#: agent columns: position (m), heading (rad), velocity (m/s), box length and width (m)
AGENT_FIELDS = ("x", "y", "heading", "vx", "vy", "length", "width")


def forecast(agents: np.ndarray, steps: int, dt: float = DT) -> np.ndarray:
    """Constant-velocity forecasts ``(S, A, 7)`` of ``agents (A, 7)`` (:data:`AGENT_FIELDS`) at
    ``0, dt, …, (steps−1)·dt`` seconds: positions move with the velocity, the rest stays."""
    a = np.asarray(agents, np.float64).reshape(-1, 7)
    t = np.arange(steps) * dt
    out = np.repeat(a[None], steps, axis=0)
    out[..., 0] += t[:, None] * a[None, :, 3]
    out[..., 1] += t[:, None] * a[None, :, 4]
    return out


def colliding(
    candidates: np.ndarray,
    agents: np.ndarray,
    *,
    speed: float,
    acceleration: float = 0.0,
    yaw_rate: float = 0.0,
    horizon_s: float = 4.0,
) -> np.ndarray:
    """``(K,)`` bool: which candidates ``(K, 8, 3)`` (ego rear-axle frame, 0.5 s poses), tracked
    from the ego state (``speed`` m/s, ``acceleration`` m/s², ``yaw_rate`` rad/s), touch a
    constant-velocity forecast of ``agents (A, 7)`` within ``horizon_s`` seconds."""
    return np.isfinite(
        first_contact(
            candidates, agents, speed=speed, acceleration=acceleration, yaw_rate=yaw_rate, horizon_s=horizon_s
        )
    )


def first_contact(
    candidates: np.ndarray,
    agents: np.ndarray,
    *,
    speed: float,
    acceleration: float = 0.0,
    yaw_rate: float = 0.0,
    horizon_s: float = 4.0,
) -> np.ndarray:
    """``(K,)`` seconds from now at which each candidate's tracked rollout first touches a
    constant-velocity forecast of ``agents`` (as :func:`colliding`; at the tracker's 0.1 s
    steps), ``inf`` for one that touches none within ``horizon_s``."""
    cand = np.asarray(candidates, np.float64)
    if cand.ndim != 3 or cand.shape[1:] != (8, 3):
        raise ShapeError(f"candidates must be (K, 8, 3), got {cand.shape}")
    ag = np.asarray(agents, np.float64)
    if ag.size == 0:
        return np.full(len(cand), np.inf)
    if ag.ndim != 2 or ag.shape[1] != 7:
        raise ShapeError(f"agents must be (A, 7) {AGENT_FIELDS}, got {ag.shape}")
    if not (np.isfinite(cand).all() and np.isfinite(ag).all() and np.isfinite(speed)):
        raise ConfigError("candidates, agents and speed must be finite")
    states = simulate(reference(cand), initial_state(float(speed), float(acceleration), float(yaw_rate)))
    return contact(states, ag, horizon_s)[0]


def contact(states: np.ndarray, agents: np.ndarray, horizon_s: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """``(first contact (K,) s, clearance (K,) m)`` of tracked rollouts ``states (K, S, 11)``
    (:func:`~trajmem_models.dynamics.tracker.simulate`, 0.1 s steps) against constant-velocity
    forecasts of ``agents (A, 7)`` within ``horizon_s``: the first touching step's time
    (``inf`` for none) and the smallest centre distance less both bounding radii (``inf``
    without agents; negative where the circles overlap)."""
    ag = np.asarray(agents, np.float64).reshape(-1, 7)
    k_all = len(states)
    if len(ag) == 0:
        return np.full(k_all, np.inf), np.full(k_all, np.inf)
    steps = min(states.shape[1], int(round(horizon_s / DT)) + 1)
    fc = forecast(ag, steps)
    v = PACIFICA
    h = states[:, :steps, 2]
    cx = states[:, :steps, 0] + v.rear_axle_to_center * np.cos(h)
    cy = states[:, :steps, 1] + v.rear_axle_to_center * np.sin(h)
    reach = np.hypot(v.length, v.width) / 2 + np.hypot(fc[..., 5], fc[..., 6]) / 2  # (S, A)
    dx = cx[:, :, None] - fc[None, :, :, 0]
    dy = cy[:, :, None] - fc[None, :, :, 1]
    d2 = dx * dx + dy * dy
    near = d2 <= (reach * reach)[None]
    clearance = (np.sqrt(d2) - reach[None]).min(axis=(1, 2))
    out = np.full(k_all, np.inf)
    if near.any():
        k, s, a = np.nonzero(near)
        hit = boxes_overlap(
            np.stack([cx[k, s], cy[k, s]], -1),
            h[k, s],
            v.length,
            v.width,
            fc[s, a, :2],
            fc[s, a, 2],
            fc[s, a, 5],
            fc[s, a, 6],
        )
        np.minimum.at(out, k[hit], s[hit] * DT)  # the earliest touching step of each candidate
    return out, clearance


def scene_agents(scene: Any, t: int) -> np.ndarray:
    """``(A, 7)`` (:data:`AGENT_FIELDS`): the agents of ``scene`` (a
    :class:`~trajmem_models.scene.Scene`) observed at time index ``t``, in the ego's rear-axle
    frame of ``t`` — positions, heading and velocity rotated into it, boxes as they are."""
    if not 0 <= int(t) < scene.n_steps:
        raise ConfigError(
            f"t must be a time index of scene {scene.name!r} (0..{scene.n_steps - 1}), got {t!r}"
        )
    a = np.asarray(scene.agents, np.float64)[:, int(t)] if len(scene.agents) else np.zeros((0, 7))
    a = a[np.isfinite(a).all(1)]
    h0 = float(scene.rear_axle[int(t), 2])
    c, s_ = np.cos(h0), np.sin(h0)
    out = a.copy()
    out[:, :2] = scene.to_ego(int(t), a[:, :2])
    out[:, 2] = a[:, 2] - h0
    out[:, 3] = c * a[:, 3] + s_ * a[:, 4]
    out[:, 4] = -s_ * a[:, 3] + c * a[:, 4]
    return out


@dataclass(frozen=True)
class SafetyContext:
    """Per scene of a batch: the ego state (``speed (B,)`` m/s, optional ``acceleration`` and
    ``yaw_rate (B,)``) and the live agents, ``agents[b] (A_b, 7)`` in that scene's ego frame."""

    speed: np.ndarray
    agents: Sequence[np.ndarray]
    acceleration: np.ndarray | None = None
    yaw_rate: np.ndarray | None = None


#: failure probabilities of colliding candidates lie in ``[1 − CONTACT_SPREAD, 1]``
CONTACT_SPREAD = 0.01

#: the constant decelerations (m/s², mildest first) :meth:`SafetyFilter.brake` tries along a path
BRAKES = (1.0, 2.0, 3.0, 4.5, 6.0, 8.0)


def brake_along(trajectory: np.ndarray, speed: float, deceleration: float) -> np.ndarray:
    """The path of ``trajectory (8, 3)`` (rear-axle ego frame, poses at 0.5 … 4 s, from the
    origin) driven from ``speed`` (m/s) at a constant ``deceleration`` (m/s², > 0) until it
    stops: ``(8, 3)`` poses at the same 0.5 s steps, at arc length ``v·t − a·t²/2`` along the
    polyline origin → poses (x, y and the unwrapped heading interpolated; never beyond the
    path's end)."""
    traj = np.asarray(trajectory, np.float64)
    if traj.shape != (8, 3) or not np.isfinite(traj).all():
        raise ShapeError(f"trajectory must be a finite (8, 3) array, got {traj.shape}")
    for name, v in (("speed", speed), ("deceleration", deceleration)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v):
            raise ConfigError(f"{name} must be a finite number, got {v!r}")
    if speed < 0 or deceleration <= 0:
        raise ConfigError(f"speed must be >= 0 and deceleration > 0, got {speed!r} and {deceleration!r}")
    path = np.concatenate([np.zeros((1, 3)), traj])
    path[:, 2] = np.unwrap(path[:, 2])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))])
    t = np.arange(1, 9) * 0.5
    stop = speed / deceleration
    s = np.where(t < stop, speed * t - 0.5 * deceleration * t * t, 0.5 * speed * stop)
    s = np.minimum(s, arc[-1])
    keep = np.concatenate([[True], np.diff(arc) > 1e-9])  # a standing path: repeated poses
    return np.stack([np.interp(s, arc[keep], path[keep, j]) for j in range(3)], axis=1)


class SafetyFilter:
    """A :class:`trajmem.Gate`: failure probability 0 for candidates that touch no
    constant-velocity forecast of the live agents within ``horizon_s`` (:func:`first_contact`),
    and ``1 − 0.01 · t / horizon_s`` for one that first touches one after ``t`` seconds: at
    least 0.99, so rejected at every threshold below that, and where every candidate collides
    the one that meets an agent last has the lowest (what ``select(..., fallback="least_risk")``
    then takes: braking buys time to re-plan). With ``gate`` (another Gate) the larger of both:
    a colliding candidate is rejected whatever the learned gate says. ``context`` is a
    :class:`SafetyContext`, or an object with a ``safety`` attribute holding one (and whatever
    ``gate`` reads)."""

    def __init__(self, gate: Any = None, *, horizon_s: float = 4.0) -> None:
        if not 0 < horizon_s <= 4.0:
            raise ConfigError(f"horizon_s must be in (0, 4] seconds, got {horizon_s!r}")
        self.gate, self.horizon_s = gate, float(horizon_s)

    @staticmethod
    def _context(context: Any) -> SafetyContext:
        ctx = context if isinstance(context, SafetyContext) else getattr(context, "safety", None)
        if not isinstance(ctx, SafetyContext):
            raise ConfigError("SafetyFilter needs a SafetyContext (or a context with .safety)")
        return ctx

    def brake(self, trajectory: np.ndarray, context: Any, index: int = 0) -> np.ndarray:
        """The path of ``trajectory (8, 3)`` re-timed to brake (:func:`brake_along`) at the
        mildest of :data:`BRAKES` whose tracked rollout touches no forecast agent of scene
        ``index`` of ``context`` within the horizon, else at the one that touches latest —
        what a planner does when the gate rejects every candidate (``RetrievalPlanner(
        fallback="brake")``): keep the least risky path, slow down along it. ``(8, 3)``."""
        ctx = self._context(context)
        if not 0 <= int(index) < len(ctx.speed):
            raise ConfigError(
                f"index must be a scene of the context (0..{len(ctx.speed) - 1}), got {index!r}"
            )
        b = int(index)
        v0 = float(ctx.speed[b])
        acc = 0.0 if ctx.acceleration is None else float(ctx.acceleration[b])
        yaw = 0.0 if ctx.yaw_rate is None else float(ctx.yaw_rate[b])
        options = np.stack([brake_along(trajectory, max(v0, 0.0), a) for a in BRAKES])
        t = first_contact(
            options, ctx.agents[b], speed=v0, acceleration=acc, yaw_rate=yaw, horizon_s=self.horizon_s
        )
        free = np.flatnonzero(~np.isfinite(t))
        return options[free[0] if len(free) else int(np.argmax(t))]

    def failure_probability(self, candidates: Any, context: Any) -> np.ndarray:
        ctx = self._context(context)
        traj = np.asarray(candidates.trajectories)
        b = traj.shape[0]
        if len(ctx.speed) != b or len(ctx.agents) != b:
            raise ShapeError(f"the safety context holds {len(ctx.speed)} scenes, the candidates {b}")
        acc = np.zeros(b) if ctx.acceleration is None else np.asarray(ctx.acceleration, np.float64)
        yaw = np.zeros(b) if ctx.yaw_rate is None else np.asarray(ctx.yaw_rate, np.float64)
        t = np.stack(
            [
                first_contact(traj[i], ctx.agents[i], speed=float(ctx.speed[i]), acceleration=float(acc[i]),
                              yaw_rate=float(yaw[i]), horizon_s=self.horizon_s)
                for i in range(b)
            ]
        )  # fmt: skip
        hit = np.isfinite(t)
        p = np.where(hit, 1.0 - CONTACT_SPREAD * np.where(hit, t, 0.0) / self.horizon_s, 0.0)
        if self.gate is not None:
            p = np.maximum(p, np.asarray(self.gate.failure_probability(candidates, context), np.float64))
        return p
