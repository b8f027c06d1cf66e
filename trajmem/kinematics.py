"""Comfort bounds and finite-difference kinematics of trajectories.

Bounds are nuPlan's, as NAVSIM's PDM score uses them (docs/conventions.md, Conventions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ComfortBounds:
    """Comfort limits (SI units: m/s², m/s³, rad/s, rad/s²)."""

    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93


COMFORT = ComfortBounds()


@dataclass(frozen=True)
class Kinematics:
    """Per-step kinematics of ``(N, T)`` state sequences, SI units."""

    speed: np.ndarray
    lon_accel: np.ndarray
    lat_accel: np.ndarray
    jerk: np.ndarray
    lon_jerk: np.ndarray
    yaw_rate: np.ndarray
    yaw_accel: np.ndarray

    def within(self, bounds: ComfortBounds = COMFORT, tol: float = 0.0) -> np.ndarray:
        """``(N,)`` bool: every step of a sequence respects ``bounds`` (plus ``tol`` slack)."""
        b = bounds
        ok = (self.lon_accel >= b.min_lon_accel - tol) & (self.lon_accel <= b.max_lon_accel + tol)
        ok &= np.abs(self.lat_accel) <= b.max_abs_lat_accel + tol
        ok_j = (np.abs(self.jerk) <= b.max_abs_jerk + tol) & (
            np.abs(self.lon_jerk) <= b.max_abs_lon_jerk + tol
        )
        ok_y = np.abs(self.yaw_rate) <= b.max_abs_yaw_rate + tol
        ok_ya = np.abs(self.yaw_accel) <= b.max_abs_yaw_accel + tol
        return ok.all(-1) & ok_j.all(-1) & ok_y.all(-1) & ok_ya.all(-1)


def from_states(speed: np.ndarray, yaw_rate: np.ndarray, dt: float) -> Kinematics:
    """Kinematics from ``(N, S)`` speed (m/s) and yaw rate (rad/s) sampled every ``dt`` s.

    Jerk is the derivative of the magnitude of the acceleration vector, as nuPlan computes it.
    """
    speed = np.asarray(speed, dtype=np.float64)
    yaw_rate = np.asarray(yaw_rate, dtype=np.float64)
    lon = np.gradient(speed, dt, axis=-1)
    lat = speed * yaw_rate
    mag = np.hypot(lon, lat)
    return Kinematics(
        speed=speed,
        lon_accel=lon,
        lat_accel=lat,
        jerk=np.gradient(mag, dt, axis=-1),
        lon_jerk=np.gradient(lon, dt, axis=-1),
        yaw_rate=yaw_rate,
        yaw_accel=np.gradient(yaw_rate, dt, axis=-1),
    )


def from_poses(trajectories: np.ndarray, dt: float = 0.5, prepend_origin: bool = True) -> Kinematics:
    """Finite-difference kinematics of ``(N, T, 3)`` poses sampled every ``dt`` seconds.

    With ``prepend_origin`` the ego origin (0, 0, 0) is the first sample. Coarse at 0.5 s:
    use it for statistics, not for certifying a single trajectory.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    if prepend_origin:
        traj = np.concatenate([np.zeros_like(traj[:, :1]), traj], axis=1)
    step = np.diff(traj[..., :2], axis=1)
    speed = np.linalg.norm(step, axis=-1) / dt
    speed = np.concatenate([speed[:, :1], speed], axis=1)
    yaw_rate = np.gradient(np.unwrap(traj[..., 2], axis=1), dt, axis=1)
    return from_states(speed, yaw_rate, dt)
