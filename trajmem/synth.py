"""Seeded generator of kinematically feasible ego trajectories (the embedded default).

A kinematic bicycle model (rear-axle reference) is integrated at 10 Hz from t−1.5 s to t+4 s
under speed and yaw-rate profiles for six manoeuvres: standstill, cruising, accelerating,
braking (to a smooth stop where it comes to one), turning and lane changes. Longitudinal jerk,
lateral jerk and yaw acceleration are rate-limited and acceleration, yaw rate and lateral
acceleration clipped, with a margin, inside the comfort bounds of docs/conventions.md; every sample is
checked against those bounds at 10 Hz before it is returned.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError
from .kinematics import COMFORT, from_states

SCENARIOS = ("standstill", "cruising", "accelerating", "braking", "turning", "lane_change")
DEFAULT_WEIGHTS = {
    "standstill": 0.08,
    "cruising": 0.30,
    "accelerating": 0.12,
    "braking": 0.15,
    "turning": 0.20,
    "lane_change": 0.15,
}
SIM_DT = 0.1
HISTORY_STEPS = 15  # t-1.5 s .. t at 10 Hz
FUTURE_STEPS = 40  # t .. t+4 s
_MARGIN = 0.9  # fraction of each comfort bound the generator aims to stay within


@dataclass(frozen=True, repr=False)
class SynthSet:
    """Generated scenes. Shapes: ``future (N, 8, 3)``, ``history (N, 4, 3)`` (t−1.5 … t, the
    last is the origin), ``speed (N,)`` m/s, ``acceleration (N,)`` m/s², ``command (N, 4)``
    one-hot (left, straight, right, unknown), ``scenario (N,)`` and ``log (N,)`` strings."""

    future: np.ndarray
    history: np.ndarray
    speed: np.ndarray
    acceleration: np.ndarray
    command: np.ndarray
    scenario: np.ndarray
    log: np.ndarray

    def __len__(self) -> int:
        return len(self.future)

    def windows(self) -> Any:
        """These scenes as :class:`trajmem.data.Windows` (source ``"synth"``, ``t`` = 0), e.g.
        for :func:`trajmem.data.save_windows` and the command line's ``--data``."""
        from .data.windows import Windows

        n = len(self)
        return Windows(
            future=self.future,
            history=self.history,
            speed=self.speed,
            source=np.full(n, "synth"),
            log=self.log,
            t=np.zeros(n),
        )

    def __repr__(self) -> str:
        kinds, counts = np.unique(self.scenario, return_counts=True)
        mix = ", ".join(f"{k} {c}" for k, c in zip(kinds.tolist(), counts.tolist()))
        return f"SynthSet({len(self):,} scenes, {len(set(self.log.tolist())):,} logs; {mix})"


def _profiles(kind: str, n: int, rng: np.random.Generator, t: np.ndarray):
    """Initial speed ``(n,)``, target acceleration and target yaw-rate ``(n, S)`` for one kind."""
    s = len(t)
    zeros = np.zeros((n, s))
    t0 = rng.uniform(-1.0, 2.0, size=(n, 1))
    if kind == "standstill":
        return np.zeros(n), zeros, zeros
    if kind == "cruising":
        v0 = rng.uniform(3.0, 30.0, n)
        acc = np.repeat(rng.uniform(-0.3, 0.3, (n, 1)), s, axis=1)
        kappa = rng.uniform(-0.004, 0.004, (n, 1))
        return v0, acc, kappa * v0[:, None] * np.ones((n, s))
    if kind == "accelerating":
        v0 = rng.uniform(0.0, 15.0, n)
        acc = np.where(t[None] >= t0, rng.uniform(0.5, 2.2, (n, 1)), 0.0)
        kappa = rng.uniform(-0.003, 0.003, (n, 1))
        return v0, acc, kappa * v0[:, None] * np.ones((n, s))
    if kind == "braking":
        v0 = rng.uniform(4.0, 25.0, n)
        acc = np.where(t[None] >= t0, rng.uniform(-3.6, -0.8, (n, 1)), 0.0)
        return v0, acc, zeros
    if kind == "turning":
        v0 = rng.uniform(2.0, 11.0, n)
        sign = rng.choice([-1.0, 1.0], size=(n, 1))
        kappa = sign * rng.uniform(0.04, 0.2, (n, 1))
        dur = rng.uniform(2.0, 5.0, (n, 1))
        # intersection turns: at most about 100 degrees of heading change
        w_turn = np.minimum(np.abs(kappa) * v0[:, None], _MARGIN * COMFORT.max_abs_yaw_rate)
        dur = np.minimum(dur, 1.75 / w_turn)
        on = (t[None] >= t0) & (t[None] <= t0 + dur)
        acc = np.repeat(rng.uniform(-0.8, 0.3, (n, 1)), s, axis=1)
        return v0, acc, np.where(on, kappa * v0[:, None], 0.0)
    if kind == "lane_change":
        v0 = rng.uniform(8.0, 30.0, n)
        period = rng.uniform(3.0, 5.0, (n, 1))
        offset = rng.choice([-1.0, 1.0], size=(n, 1)) * rng.uniform(2.5, 3.8, (n, 1))
        amp = 2 * np.pi * offset / (v0[:, None] * period**2)
        tau = t[None] - t0
        on = (tau >= 0) & (tau <= period)
        yaw = np.where(on, amp * np.sin(2 * np.pi * tau / period), 0.0)
        acc = np.repeat(rng.uniform(-0.3, 0.5, (n, 1)), s, axis=1)
        return v0, acc, yaw
    raise ConfigError(f"unknown scenario {kind!r}; choose from {SCENARIOS}")


def _simulate(v0: np.ndarray, acc_target: np.ndarray, yaw_target: np.ndarray):
    """Integrate the bicycle model with rate limits; returns x, y, heading, v, yaw rate ``(n, S)``."""
    b = COMFORT
    n, s = acc_target.shape
    dt = SIM_DT
    x = np.zeros((n, s))
    y = np.zeros((n, s))
    psi = np.zeros((n, s))
    v = np.zeros((n, s))
    w = np.zeros((n, s))
    a = np.zeros((n, s))
    v[:, 0] = v0
    a_prev = np.zeros(n)
    w_prev = np.zeros(n)
    j_lon = 0.8 * b.max_abs_lon_jerk
    j_lat = 4.5
    for i in range(s):
        vi = v[:, i]
        # longitudinal: smooth stop (a = -v) once braking would otherwise hit zero speed
        a_des = np.maximum(acc_target[:, i], -1.0 * vi)
        a_des = np.clip(a_des, _MARGIN * b.min_lon_accel, _MARGIN * b.max_lon_accel)
        ai = a_prev + np.clip(a_des - a_prev, -j_lon * dt, j_lon * dt)
        # lateral: yaw acceleration limited, and lateral jerk (a·w + v·w') kept moderate
        w_max = np.minimum(_MARGIN * b.max_abs_yaw_rate, _MARGIN * b.max_abs_lat_accel / np.maximum(vi, 1e-3))
        w_des = np.clip(yaw_target[:, i], -w_max, w_max)
        rate = np.minimum(
            _MARGIN * b.max_abs_yaw_accel,
            np.maximum(j_lat - np.abs(ai * w_prev), 0.5) / np.maximum(vi, 1.0),
        )
        wi = w_prev + np.clip(w_des - w_prev, -rate * dt, rate * dt)
        wi = np.where(vi < 1e-3, 0.0, wi)  # a car at rest does not yaw
        a[:, i], w[:, i] = ai, wi
        if i + 1 < s:
            v[:, i + 1] = np.maximum(vi + ai * dt, 0.0)
            psi[:, i + 1] = psi[:, i] + wi * dt
            vm = 0.5 * (vi + v[:, i + 1])
            hm = psi[:, i] + 0.5 * wi * dt
            x[:, i + 1] = x[:, i] + vm * np.cos(hm) * dt
            y[:, i + 1] = y[:, i] + vm * np.sin(hm) * dt
        a_prev, w_prev = ai, wi
    return x, y, psi, v, w


def _to_ego_frame(x, y, psi, i0: int):
    """Express poses in the frame of step ``i0``: x forward, y left, heading relative."""
    dx = x - x[:, i0 : i0 + 1]
    dy = y - y[:, i0 : i0 + 1]
    c = np.cos(psi[:, i0 : i0 + 1])
    s = np.sin(psi[:, i0 : i0 + 1])
    return c * dx + s * dy, -s * dx + c * dy, psi - psi[:, i0 : i0 + 1]


def _command(future: np.ndarray) -> np.ndarray:
    lateral = future[:, -1, 1]
    idx = np.where(lateral > 2.0, 0, np.where(lateral < -2.0, 2, 1))
    onehot = np.zeros((len(future), 4), dtype=np.float32)
    onehot[np.arange(len(future)), idx] = 1.0
    return onehot


def generate(
    n: int,
    *,
    seed: int = 42,
    weights: Mapping[str, float] | None = None,
    windows_per_log: int = 16,
) -> SynthSet:
    """Generate ``n`` feasible scenes with a seeded numpy generator.

    ``weights`` maps scenario names to relative frequencies (default :data:`DEFAULT_WEIGHTS`).
    Scenes are grouped into synthetic logs of ``windows_per_log`` so that splits by log work
    as on real data. The same ``(n, seed, weights)`` always gives the same arrays.
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ConfigError(f"n must be a positive integer, got {n!r}")
    weights = dict(DEFAULT_WEIGHTS if weights is None else weights)
    unknown = set(weights) - set(SCENARIOS)
    if unknown:
        raise ConfigError(f"unknown scenario(s) {sorted(unknown)}; choose from {SCENARIOS}")
    w = np.array([max(float(weights.get(k, 0.0)), 0.0) for k in SCENARIOS])
    if not np.isfinite(w).all() or w.sum() <= 0:
        raise ConfigError(f"scenario weights must be finite and not all zero, got {weights}")
    rng = np.random.default_rng(seed)
    kinds = rng.choice(len(SCENARIOS), size=n, p=w / w.sum())
    t = np.arange(-HISTORY_STEPS, FUTURE_STEPS + 1) * SIM_DT
    steps = len(t)
    x = np.zeros((n, steps))
    y = np.zeros((n, steps))
    psi = np.zeros((n, steps))
    v = np.zeros((n, steps))
    wr = np.zeros((n, steps))
    for k, kind in enumerate(SCENARIOS):
        idx = np.flatnonzero(kinds == k)
        if len(idx) == 0:
            continue
        v0, acc, yaw = _profiles(kind, len(idx), rng, t)
        x[idx], y[idx], psi[idx], v[idx], wr[idx] = _simulate(v0, acc, yaw)
    ok = from_states(v, wr, SIM_DT).within(COMFORT)
    if not ok.all():  # never expected; refuse to hand out an infeasible sample
        bad = int(np.flatnonzero(~ok)[0])
        raise RuntimeError(f"synth produced a trajectory outside the comfort bounds (row {bad})")
    i0 = HISTORY_STEPS
    ex, ey, eh = _to_ego_frame(x, y, psi, i0)
    fut_idx = i0 + np.arange(5, FUTURE_STEPS + 1, 5)
    hist_idx = i0 + np.array([-15, -10, -5, 0])
    future = np.stack([ex[:, fut_idx], ey[:, fut_idx], eh[:, fut_idx]], axis=-1).astype(np.float32)
    history = np.stack([ex[:, hist_idx], ey[:, hist_idx], eh[:, hist_idx]], axis=-1).astype(np.float32)
    acc_now = np.asarray(np.gradient(v, SIM_DT, axis=1))[:, i0]
    # the seed is part of the log's name: sets of two seeds never share a log identity, so
    # exclude={"log": ...} between them excludes nothing that is not the query's own
    logs = np.array([f"synth-{seed}-{i // max(int(windows_per_log), 1):05d}" for i in range(n)])
    return SynthSet(
        future=future,
        history=history,
        speed=v[:, i0].astype(np.float32),
        acceleration=acc_now.astype(np.float32),
        command=_command(future),
        scenario=np.array(SCENARIOS)[kinds],
        log=logs,
    )


def trajectories(n: int, *, seed: int = 42) -> np.ndarray:
    """Just the ``(n, 8, 3)`` float32 futures of :func:`generate`."""
    return generate(n, seed=seed).future
