"""Queries: latents in the space of one encoder, and the producers that make them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._validate import as_float_array, check_finite
from .errors import ConfigError, ShapeError


@dataclass(frozen=True, eq=False)
class Query:
    """Query latents ``(B, T, D)`` (or ``(T, D)`` for one) and the fingerprint of their encoder.

    Flattened keys ``(B, T·D)`` are accepted too. The memory normalises them as its schema
    says and refuses a query whose fingerprint is not its encoder's.
    """

    latents: np.ndarray
    fingerprint: str

    def __post_init__(self) -> None:
        if not isinstance(self.fingerprint, str) or not self.fingerprint:
            raise ConfigError(f"Query.fingerprint must be a non-empty string, got {self.fingerprint!r}")
        arr = as_float_array(self.latents, "query latents", None)  # float64 stays float64
        if arr.ndim not in (1, 2, 3):
            raise ShapeError(f"query latents must be (B, T, D), (T, D) or (B, T·D); got {arr.shape}")
        check_finite(arr, "query latents")
        arr.setflags(write=False)
        object.__setattr__(self, "latents", arr)

    def __len__(self) -> int:
        return 1 if self.latents.ndim == 1 else len(self.latents)


@runtime_checkable
class QueryProducer(Protocol):
    """Anything that turns a batch of scene inputs into a :class:`Query` (e.g. an intent
    predictor, or the baselines of :mod:`trajmem.producers`)."""

    def produce(self, batch: Any) -> Query: ...


class _Scenes(Protocol):
    """Scene inputs of the baseline producers: ``future (B, T, 3)`` (oracle),
    ``history (B, 4, 3)`` (t−1.5 … t) and ``speed (B,)`` m/s (constant velocity)."""

    future: np.ndarray
    history: np.ndarray
    speed: np.ndarray


def _encode_query(encoder: Any, trajectories: np.ndarray) -> Query:
    return Query(encoder.encode(trajectories), encoder.fingerprint)


class OracleProducer:
    """Encodes the ground-truth future: the ceiling of any query producer."""

    name = "oracle"

    def __init__(self, encoder: Any) -> None:
        self.encoder = encoder

    def produce(self, batch: _Scenes) -> Query:
        return _encode_query(self.encoder, np.asarray(batch.future))


def constant_velocity(
    history: np.ndarray, speed: np.ndarray | None = None, horizon: int = 8, dt: float = 0.5
) -> np.ndarray:
    """Constant-velocity extrapolation ``(B, horizon, 3)`` along the current heading (x).

    The speed is ``speed`` where given, else the displacement of the last history step
    divided by ``dt``.
    """
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 3 or history.shape[1] < 2 or history.shape[2] < 2:
        raise ShapeError(f"history must be (B, H >= 2, 3), got shape {history.shape}")
    if speed is None:
        speed = np.linalg.norm(history[:, -1, :2] - history[:, -2, :2], axis=-1) / dt
    speed = np.asarray(speed, dtype=np.float64).reshape(-1)
    if speed.shape != (len(history),):
        raise ShapeError(f"speed must be ({len(history)},), got shape {speed.shape}")
    check_finite(speed, "speed")
    steps = dt * np.arange(1, horizon + 1)
    out = np.zeros((len(history), horizon, 3))
    out[:, :, 0] = speed[:, None] * steps[None]
    return out.astype(np.float32)


class ConstantVelocityProducer:
    """Encodes the constant-velocity extrapolation of the ego history."""

    name = "constant_velocity"

    def __init__(self, encoder: Any, horizon: int = 8) -> None:
        self.encoder = encoder
        self.horizon = horizon

    def produce(self, batch: _Scenes) -> Query:
        cv = constant_velocity(batch.history, getattr(batch, "speed", None), self.horizon)
        return _encode_query(self.encoder, cv)
