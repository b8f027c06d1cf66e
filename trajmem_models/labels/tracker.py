"""Tracking a proposal from the current ego state at 10 Hz, as NAVSIM does before scoring: a
kinematic bicycle model driven by an LQR lateral controller and a speed controller, vectorised
over every candidate at once.

Simplifications against nuPlan's ``LQRTracker`` (documented, deliberate):
- the lateral LQR acts on (lateral error, heading error) with curvature as the input, gains
  from the discrete Riccati equation solved per reference speed (a lookup table, 0–40 m/s);
- the longitudinal loop is a proportional controller on speed and along-track position error
  with the reference acceleration as feed-forward (nuPlan: an LQR on speed);
- actuation limits: acceleration in [−6, 3] m/s², steering angle ±0.6 rad, steering rate
  ±0.8 rad/s, wheelbase 3.089 m (nuPlan's Pacifica), so a proposal that asks for more than a
  car can do is visibly not followed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

DT = 0.1
WHEELBASE = 3.089
MAX_ACCEL, MIN_ACCEL = 3.0, -6.0
MAX_STEER = 0.6
MAX_STEER_RATE = 0.8
K_SPEED = 1.5
K_STATION = 1.0
_SPEEDS = np.linspace(0.0, 40.0, 81)


def _gain_table() -> np.ndarray:
    q, r = np.diag([1.0, 3.0]), np.array([[40.0]])
    gains = []
    for v in np.maximum(_SPEEDS, 0.5):
        a = np.array([[1.0, v * DT], [0.0, 1.0]])
        b = np.array([[0.5 * v * v * DT * DT], [v * DT]])
        p = solve_discrete_are(a, b, q, r)
        gains.append(np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)[0])
    return np.array(gains)  # (S, 2)


_GAINS = _gain_table()


@dataclass(frozen=True)
class Track:
    """Tracked states at 10 Hz, ``(N, S)`` each with S = 41 (t = 0 … 4 s): ``x, y, heading``
    (ego frame of the start), ``speed`` (m/s), ``accel`` (m/s²), ``yaw_rate`` (rad/s)."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray

    @property
    def poses(self) -> np.ndarray:
        return np.stack([self.x, self.y, self.heading], axis=-1)


def reference(candidates: np.ndarray, dt_in: float = 0.5) -> np.ndarray:
    """``(N, T, 3)`` poses every ``dt_in`` s → ``(N, T·dt_in/DT + 1, 3)`` at 10 Hz from the origin."""
    c = np.asarray(candidates, np.float64)
    n, t = c.shape[:2]
    full = np.concatenate([np.zeros((n, 1, 3)), c], axis=1)
    full[..., 2] = np.unwrap(full[..., 2], axis=1)
    t_in = np.arange(t + 1) * dt_in
    t_out = np.arange(int(round(t * dt_in / DT)) + 1) * DT
    out = np.empty((n, len(t_out), 3))
    for ch in range(3):
        # linear interpolation along time, vectorised over candidates
        idx = np.clip(np.searchsorted(t_in, t_out, side="right") - 1, 0, t - 1)
        w = (t_out - t_in[idx]) / dt_in
        out[..., ch] = full[:, idx, ch] * (1 - w) + full[:, idx + 1, ch] * w
    return out


def track(candidates: np.ndarray, speed0: np.ndarray, accel0: np.ndarray | None = None) -> Track:
    """Track ``(N, 8, 3)`` ego-frame proposals from the ego state ``(0, 0, 0)`` at speed
    ``speed0 (N,)`` (or a scalar)."""
    ref = reference(candidates)
    n, s = ref.shape[:2]
    v_ref = np.linalg.norm(np.gradient(ref[..., :2], DT, axis=1), axis=-1)
    a_ref = np.gradient(v_ref, DT, axis=1)
    yaw_ref = np.gradient(ref[..., 2], DT, axis=1)
    kappa_ref = yaw_ref / np.maximum(v_ref, 0.5)
    x = np.zeros((n, s))
    y = np.zeros((n, s))
    h = np.zeros((n, s))
    v = np.zeros((n, s))
    acc = np.zeros((n, s))
    yaw = np.zeros((n, s))
    v[:, 0] = np.broadcast_to(np.asarray(speed0, np.float64), (n,))
    acc[:, 0] = 0.0 if accel0 is None else np.broadcast_to(accel0, (n,))
    steer = np.arctan(kappa_ref[:, 0] * WHEELBASE).clip(-MAX_STEER, MAX_STEER)
    for i in range(s - 1):
        # errors in the frame of the reference pose of the next step
        rx, ry, rh = ref[:, i, 0], ref[:, i, 1], ref[:, i, 2]
        dx, dy = x[:, i] - rx, y[:, i] - ry
        e_lat = -np.sin(rh) * dx + np.cos(rh) * dy
        e_lon = np.cos(rh) * dx + np.sin(rh) * dy
        e_head = np.angle(np.exp(1j * (h[:, i] - rh)))
        kx = np.stack([np.interp(v[:, i], _SPEEDS, _GAINS[:, j]) for j in range(2)], axis=1)
        kappa = kappa_ref[:, i] - (kx[:, 0] * e_lat + kx[:, 1] * e_head)
        target = np.arctan(kappa * WHEELBASE).clip(-MAX_STEER, MAX_STEER)
        steer = steer + np.clip(target - steer, -MAX_STEER_RATE * DT, MAX_STEER_RATE * DT)
        a = a_ref[:, i] + K_SPEED * (v_ref[:, i + 1] - v[:, i]) - K_STATION * e_lon
        a = np.clip(a, MIN_ACCEL, MAX_ACCEL)
        a = np.where(v[:, i] + a * DT < 0, -v[:, i] / DT, a)  # stop, never reverse
        yaw[:, i] = v[:, i] * np.tan(steer) / WHEELBASE
        acc[:, i] = a
        x[:, i + 1] = x[:, i] + v[:, i] * np.cos(h[:, i]) * DT
        y[:, i + 1] = y[:, i] + v[:, i] * np.sin(h[:, i]) * DT
        h[:, i + 1] = h[:, i] + yaw[:, i] * DT
        v[:, i + 1] = v[:, i] + a * DT
    yaw[:, -1], acc[:, -1] = yaw[:, -2], acc[:, -2]
    return Track(x=x, y=y, heading=h, speed=v, accel=acc, yaw_rate=yaw)
