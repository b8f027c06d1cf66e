"""NAVSIM's comfort test on simulated ego states, without NAVSIM: a port of
``pdm_comfort_metrics.ego_is_comfortable`` (v2.2), same filters, windows and strict bounds.

- longitudinal and lateral acceleration: the rear-axle acceleration moved to the box centre
  (rigid body: + centripetal and angular terms), Savitzky–Golay smoothed (window 8, order 2);
- jerk magnitude: |rear-axle acceleration| smoothed (window 8), then its derivative (window 15);
- longitudinal jerk: the derivative (window 15) of the smoothed centre acceleration x;
- yaw rate and yaw acceleration: derivatives of the unwrapped heading (window 5; orders 2, 3);
- every value rounded to 8 decimals and strictly inside nuPlan's bounds (docs/conventions.md).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from trajmem.kinematics import COMFORT

from ..scene.vehicle import PACIFICA


def _derivative(y: np.ndarray, dt: float, window: int, order: int, deriv: int) -> np.ndarray:
    return savgol_filter(
        y, polyorder=order, window_length=min(window, y.shape[-1]), deriv=deriv, delta=dt, axis=-1
    )


def _centre_accel(states: np.ndarray) -> np.ndarray:
    """``(N, S, 2)`` acceleration at the box centre from rear-axle states (body frame)."""
    d = PACIFICA.rear_axle_to_center
    w, dw = states[..., 9], states[..., 10]
    acc = states[..., 5:7].copy()
    acc[..., 0] += d * w**2 + d * dw
    # nuPlan's get_acceleration_shifted adds displacement · (ω² + ω̇) to both components, and
    # the displacement is (d, 0): only x changes
    return acc


def comfort_terms(states: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """``(N, 6)`` bool: lon accel, lat accel, jerk, lon jerk, yaw accel, yaw rate within bounds,
    for ``states (N, S, 11)`` (:data:`.tracker.STATE`) sampled every ``dt`` s."""
    b = COMFORT
    n_time = states.shape[1]
    centre = _centre_accel(states)
    lon = np.round(savgol_filter(centre[..., 0], polyorder=2, window_length=min(8, n_time), axis=-1), 8)
    lat = np.round(savgol_filter(centre[..., 1], polyorder=2, window_length=min(8, n_time), axis=-1), 8)
    mag = savgol_filter(
        np.hypot(states[..., 5], states[..., 6]), polyorder=2, window_length=min(8, n_time), axis=-1
    )
    jerk = np.round(_derivative(np.round(mag, 8), dt, 15, 2, 1), 8)
    lon_jerk = np.round(_derivative(lon, dt, 15, 2, 1), 8)
    heading = states[..., 2]
    adj = np.zeros_like(heading)
    adj[..., 1:] = np.cumsum(np.round(np.diff(heading, axis=-1) / (2 * np.pi)), axis=-1)
    unwrapped = heading - 2 * np.pi * adj
    yaw_rate = np.round(_derivative(unwrapped, dt, 5, 2, 1), 8)
    yaw_accel = np.round(_derivative(unwrapped, dt, 5, 3, 2), 8)

    def within(x, lo, hi):
        return ((x > lo) & (x < hi)).all(-1)

    return np.stack(
        [
            within(lon, b.min_lon_accel, b.max_lon_accel),
            within(lat, -b.max_abs_lat_accel, b.max_abs_lat_accel),
            within(jerk, -b.max_abs_jerk, b.max_abs_jerk),
            within(lon_jerk, -b.max_abs_lon_jerk, b.max_abs_lon_jerk),
            within(yaw_accel, -b.max_abs_yaw_accel, b.max_abs_yaw_accel),
            within(yaw_rate, -b.max_abs_yaw_rate, b.max_abs_yaw_rate),
        ],
        axis=1,
    )


def is_comfortable(states: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """``(N,)`` float 1.0 where every comfort term holds (NAVSIM v1's C)."""
    return comfort_terms(states, dt).all(1).astype(np.float64)  # type: ignore[return-value]
