"""Tracking a proposal from the current ego state at 10 Hz, as NAVSIM does before scoring.

A numpy port of NAVSIM's ``PDMSimulator`` (v2.2: ``BatchLQRTracker`` driving a
``BatchKinematicBicycleModel``, both themselves batch versions of nuPlan's ``LQRTracker`` and
``KinematicBicycleModel``), with the same parameters, so the built-in evaluator needs neither
NAVSIM nor nuPlan and tracks every candidate the way NAVSIM's scorer sees it:

- the reference is the proposal interpolated at 10 Hz from the current rear-axle pose;
- velocity and curvature profiles are fitted to it by regularised least squares (jerk penalty
  1e-4, curvature-rate penalty 1e-2);
- a one-step longitudinal LQR (Q 10, R 1) on the speed 10 steps ahead, a lateral LQR (Q diag(1,
  10, 0), R 1) on lateral error, heading error and steering angle over 10 steps, a P controller
  (gain 0.5) when reference and ego are below 0.2 m/s;
- the bicycle model (rear-axle reference, Pacifica wheelbase 3.089 m, steering ±60°) with
  first-order lags on acceleration (0.2 s) and steering (0.05 s), Euler steps of 0.1 s.

States are ``(N, S, 11)`` in NAVSIM's ``StateIndex`` order (:data:`STATE`): x, y, heading,
velocity x/y, acceleration x/y (rear axle, body frame), steering angle and rate, angular
velocity and acceleration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scene.vehicle import PACIFICA

DT = 0.1
STATE = {
    "x": 0,
    "y": 1,
    "heading": 2,
    "vx": 3,
    "vy": 4,
    "ax": 5,
    "ay": 6,
    "steer": 7,
    "steer_rate": 8,
    "yaw_rate": 9,
    "yaw_accel": 10,
}
N_STATE = len(STATE)

# BatchLQRTracker / BatchKinematicBicycleModel defaults (NAVSIM v2.2)
Q_LON, R_LON = 10.0, 1.0
Q_LAT = np.diag([1.0, 10.0, 0.0])
R_LAT = 1.0
HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOP_GAIN = 0.5
STOP_VELOCITY = 0.2
MAX_STEER = PACIFICA.max_steering  # ±60°
ACCEL_TAU = 0.2
STEER_TAU = 0.05


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def reference(candidates: np.ndarray, dt_in: float = 0.5) -> np.ndarray:
    """``(N, T, 3)`` poses every ``dt_in`` s → ``(N, T·dt_in/DT + 1, 3)`` at 10 Hz from the origin
    (linear in x, y and the unwrapped heading, as nuPlan's ``InterpolatedTrajectory``)."""
    c = np.asarray(candidates, np.float64)
    n, t = c.shape[:2]
    full = np.concatenate([np.zeros((n, 1, 3)), c], axis=1)
    full[..., 2] = np.unwrap(full[..., 2], axis=1)
    t_in = np.arange(t + 1) * dt_in
    t_out = np.arange(int(round(t * dt_in / DT)) + 1) * DT
    idx = np.clip(np.searchsorted(t_in, t_out, side="right") - 1, 0, t - 1)
    w = (t_out - t_in[idx]) / dt_in
    return full[:, idx] * (1 - w)[None, :, None] + full[:, idx + 1] * w[None, :, None]


def _profiles(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity ``(N, S)`` and curvature ``(N, S-1)`` profiles fitted to ``poses (N, S, 3)``
    (NAVSIM's ``get_velocity_curvature_profiles_with_derivatives_from_poses``)."""
    d = np.diff(poses, axis=1)
    xy, dh = d[..., :2], _wrap(d[..., 2])
    n, m = xy.shape[:2]
    heading = poses[:, :-1, 2]
    y = xy.reshape(n, -1)
    col = np.zeros(y.shape)
    col[:, 0::2], col[:, 1::2] = np.cos(heading), np.sin(heading)
    a = np.repeat(col[..., None] * DT**2, m, axis=2)
    a[..., 0] = col * DT
    a[:, np.repeat(np.triu(np.ones((m, m), bool), k=1), 2, axis=0)] = 0.0
    # NAVSIM's (and nuPlan's) banded difference matrix: its second assignment overwrites the
    # first, leaving [-I | e_last] rather than a difference operator; kept so tracks agree
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)
    r = np.block([np.zeros((m - 2, 1)), band])
    at = a.transpose(0, 2, 1)
    # NAVSIM takes pinv(M) @ Aᵀ y; M is symmetric positive definite here (A has full column
    # rank, the penalties add a positive semi-definite and, below, a positive diagonal), so
    # pinv(M) = M⁻¹ and a solve gives the same to rounding at a fraction of a batched SVD's cost
    x = _solve(at @ a + JERK_PENALTY * (r.T @ r), np.einsum("bij,bj->bi", at, y))
    velocity = x[:, :1] + np.pad(np.cumsum(x[:, 1:] * DT, axis=-1), [(0, 0), (1, 0)])
    a2 = np.repeat(np.tri(m)[None], n, axis=0)
    a2[:, :, 0] = velocity * DT
    a2[:, 1:, 1:] *= (velocity * DT**2)[:, None, 1:].transpose(0, 2, 1)
    q = CURVATURE_RATE_PENALTY * np.eye(m)
    q[0, 0] = INITIAL_CURVATURE_PENALTY
    a2t = a2.transpose(0, 2, 1)
    k = _solve(a2t @ a2 + q, np.einsum("bij,bj->bi", a2t, dh))
    curvature = k[:, :1] + np.pad(np.cumsum(k[:, 1:] * DT, axis=-1), [(0, 0), (1, 0)])
    return velocity, curvature


def _solve(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``M⁻¹ b`` for symmetric positive definite ``m (N, n, n)``, ``b (N, n)``: ``(N, n)``."""
    return np.linalg.solve(m, b[..., None])[..., 0]


def _lateral_command(state0: np.ndarray, velocity: np.ndarray, curvature: np.ndarray) -> np.ndarray:
    """Steering-rate command of the lateral LQR: ``state0 (B, 3)``, profiles ``(B, HORIZON)``.

    Each step's transition is ``[[1, v·dt, 0], [0, 1, v·dt/L], [0, 0, 1]]`` with the affine
    term ``−v·κ·dt`` on the heading error, so the horizon's error ``A·x0 + g`` and input
    response ``B`` are propagated as vectors — equal to rounding to the products NAVSIM forms
    as 3×3 matrices."""
    err = np.asarray(state0, np.float64).T.copy()  # (3, B): lateral, heading, steering
    resp = np.zeros_like(err)  # the response to a unit steering rate held over the horizon
    for v, kappa in zip(velocity.T, curvature.T):
        s, u = v * DT, v * DT / PACIFICA.wheel_base
        err[0] = err[0] + s * err[1]  # each row from the previous step's rows above it
        err[1] = err[1] + u * err[2] - v * kappa * DT
        resp[0] = resp[0] + s * resp[1]
        resp[1] = resp[1] + u * resp[2]
        resp[2] = resp[2] + DT
    err[1:] = _wrap(err[1:])
    q = np.diag(Q_LAT)
    btq = resp * q[:, None]  # Bᵀ Q (Q_LAT is diagonal)
    inv = -1.0 / ((btq * resp).sum(0) + R_LAT)
    return inv * (btq * err).sum(0)


def simulate(ref: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Track the 10 Hz references ``ref (N, S, 3)`` (rear-axle poses, ``ref[:, 0]`` the current
    pose) from the ego state ``initial (11,)`` or ``(N, 11)``: the simulated states ``(N, S, 11)``."""
    n, s = ref.shape[:2]
    out = np.zeros((n, s, N_STATE))
    out[:, 0] = np.broadcast_to(np.asarray(initial, np.float64), (n, N_STATE))
    velocity, curvature = _profiles(ref)
    wb = PACIFICA.wheel_base
    for i in range(1, s):
        cur = out[:, i - 1]
        r = ref[:, i - 1]
        dx, dy = cur[:, 0] - r[:, 0], cur[:, 1] - r[:, 1]
        lat_state = np.stack(
            [-dx * np.sin(r[:, 2]) + dy * np.cos(r[:, 2]), _wrap(cur[:, 2] - r[:, 2]), cur[:, 7]], -1
        )
        v0 = cur[:, 3]
        j = min(i - 1 + HORIZON, velocity.shape[1] - 1)
        v_ref = velocity[:, j]
        kappa = np.zeros((n, HORIZON))
        length = j - (i - 1)
        kappa[:, :length] = curvature[:, i - 1 : j]
        if length < HORIZON:
            kappa[:, length:] = curvature[:, min(j, curvature.shape[1] - 1), None]
        stop = (v_ref <= STOP_VELOCITY) & (v0 <= STOP_VELOCITY)
        accel = np.where(stop, -STOP_GAIN * (v0 - v_ref), 0.0)
        steer_rate = np.zeros(n)
        go = ~stop
        if go.any():
            bl = HORIZON * DT
            accel[go] = -1.0 / (bl * Q_LON * bl + R_LON) * bl * Q_LON * (v0[go] - v_ref[go])
            vprof = v0[go, None] + np.pad(
                np.cumsum(np.repeat(accel[go, None], HORIZON, 1) * DT, 1), [(0, 0), (1, 0)]
            )
            steer_rate[go] = _lateral_command(lat_state[go], vprof[:, :HORIZON], kappa[go])
        # bicycle model: first-order lags on the commands, then one Euler step
        a_lag = DT / (DT + ACCEL_TAU) * (accel - cur[:, 5]) + cur[:, 5]
        ideal_steer = DT * steer_rate + cur[:, 7]
        steer_lag = DT / (DT + STEER_TAU) * (ideal_steer - cur[:, 7]) + cur[:, 7]
        rate_lag = (steer_lag - cur[:, 7]) / DT
        v = cur[:, 3]
        nxt = out[:, i]
        nxt[:] = cur
        nxt[:, 0] = cur[:, 0] + v * np.cos(cur[:, 2]) * DT
        nxt[:, 1] = cur[:, 1] + v * np.sin(cur[:, 2]) * DT
        nxt[:, 2] = _wrap(cur[:, 2] + v * np.tan(cur[:, 7]) / wb * DT)  # the steering angle before
        nxt[:, 3] = cur[:, 3] + a_lag * DT
        nxt[:, 4] = 0.0
        nxt[:, 7] = np.clip(cur[:, 7] + rate_lag * DT, -MAX_STEER, MAX_STEER)
        nxt[:, 9] = nxt[:, 3] * np.tan(nxt[:, 7]) / wb
        nxt[:, 5] = a_lag
        nxt[:, 6] = 0.0
        nxt[:, 10] = (nxt[:, 9] - cur[:, 9]) / DT
        nxt[:, 8] = rate_lag
    return out


@dataclass(frozen=True)
class Track:
    """Tracked states at 10 Hz: ``states (N, S, 11)`` (:data:`STATE`), S = 41 for 4 s; the
    rear-axle pose and kinematics as ``(N, S)`` views."""

    states: np.ndarray

    @property
    def x(self) -> np.ndarray:
        return self.states[..., 0]

    @property
    def y(self) -> np.ndarray:
        return self.states[..., 1]

    @property
    def heading(self) -> np.ndarray:
        return self.states[..., 2]

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.states[..., 3], self.states[..., 4])

    @property
    def accel(self) -> np.ndarray:
        return self.states[..., 5]

    @property
    def yaw_rate(self) -> np.ndarray:
        return self.states[..., 9]

    @property
    def poses(self) -> np.ndarray:
        return self.states[..., :3]


def initial_state(speed: float, accel: float = 0.0, yaw_rate: float = 0.0) -> np.ndarray:
    """The ego state ``(11,)`` at the origin of its rear-axle frame."""
    s = np.zeros(N_STATE)
    s[3], s[5], s[9] = speed, accel, yaw_rate
    return s


def track(
    candidates: np.ndarray, speed0: np.ndarray | float, accel0: np.ndarray | float | None = None
) -> Track:
    """Track ``(N, 8, 3)`` rear-axle-frame proposals from the ego state at the origin with
    speed ``speed0`` (m/s) and longitudinal acceleration ``accel0`` (m/s², default 0)."""
    ref = reference(candidates)
    n = len(ref)
    init = np.zeros((n, N_STATE))
    init[:, 3] = np.broadcast_to(np.asarray(speed0, np.float64), (n,))
    if accel0 is not None:
        init[:, 5] = np.broadcast_to(np.asarray(accel0, np.float64), (n,))
    return Track(simulate(ref, init))
