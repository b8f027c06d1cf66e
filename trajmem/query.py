"""Queries: latents in the space of one encoder, and the producers that make them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._validate import as_float_array, as_query_batch, check_finite
from .errors import ConfigError, FingerprintMismatchError, MissingFingerprintError, ShapeError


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


def query_keys(
    query: Query | object,
    *,
    memory_fingerprint: str,
    latent_shape: tuple[int, int],
    normalization: str,
    fingerprint: str | None = None,
    unchecked: bool = False,
) -> np.ndarray:
    """Unit float32 keys ``(B, T·D)`` of a query for a memory of ``memory_fingerprint``: the
    fingerprint check (a :class:`Query` carries it; a bare array needs ``fingerprint=`` or
    ``unchecked=True``), the shared batch checks (:func:`trajmem._validate.as_query_batch`)
    and the memory's normalisation. Every memory-like search goes through here."""
    from .keys import normalize

    if isinstance(query, Query):
        if fingerprint is not None and fingerprint != query.fingerprint:
            raise FingerprintMismatchError(
                f"fingerprint= {fingerprint!r} contradicts the Query's own {query.fingerprint!r}"
            )
        fp: str | None = query.fingerprint
        lat = query.latents
    else:
        if fingerprint is None and not unchecked:
            raise MissingFingerprintError(
                "a bare array query needs fingerprint=<the encoder's fingerprint> (or "
                "unchecked=True to skip the check); pass a trajmem.Query to carry it"
            )
        fp = fingerprint
        lat = query
    if fp is not None and fp != memory_fingerprint:
        raise FingerprintMismatchError(
            f"the query was made by encoder {fp} but the memory was built by "
            f"{memory_fingerprint}; re-encode the query (or rebuild the memory) with one encoder"
        )
    t, d = latent_shape
    batch = as_query_batch(lat, t * d, latent_shape=(t, d))
    return normalize(batch, normalization, (t, d), name="query")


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


class _ExtrapolatingProducer:
    """Encodes a kinematic extrapolation of the ego history (``history``, ``speed``)."""

    name = ""

    def __init__(self, encoder: Any, horizon: int = 8) -> None:
        self.encoder = encoder
        self.horizon = horizon

    @staticmethod
    def extrapolate(history: np.ndarray, speed: np.ndarray | None, horizon: int) -> np.ndarray:
        raise NotImplementedError

    def produce(self, batch: _Scenes) -> Query:
        future = self.extrapolate(batch.history, getattr(batch, "speed", None), self.horizon)
        return _encode_query(self.encoder, future)


class ConstantVelocityProducer(_ExtrapolatingProducer):
    """Encodes the constant-velocity extrapolation of the ego history."""

    name = "constant_velocity"
    extrapolate = staticmethod(lambda h, v, n: constant_velocity(h, v, n))


def constant_turn_rate(
    history: np.ndarray, speed: np.ndarray | None = None, horizon: int = 8, dt: float = 0.5
) -> np.ndarray:
    """Constant speed and yaw rate (CTRV) extrapolation ``(B, horizon, 3)`` of the ego history.

    The yaw rate is the heading change over the last history step divided by ``dt`` (the
    current heading is 0 in the ego frame); nearly straight motion (|ω| < 1e-4 rad/s) is
    extrapolated straight.
    """
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 3 or history.shape[1] < 2 or history.shape[2] < 3:
        raise ShapeError(f"history must be (B, H >= 2, 3), got shape {history.shape}")
    check_finite(history, "history")
    if speed is None:
        speed = np.linalg.norm(history[:, -1, :2] - history[:, -2, :2], axis=-1) / dt
    v = np.asarray(speed, dtype=np.float64).reshape(-1)
    if v.shape != (len(history),):
        raise ShapeError(f"speed must be ({len(history)},), got shape {v.shape}")
    w = (history[:, -1, 2] - history[:, -2, 2]) / dt
    t = dt * np.arange(1, horizon + 1)[None]
    straight = np.abs(w) < 1e-4
    w_safe = np.where(straight, 1.0, w)[:, None]
    x = np.where(straight[:, None], v[:, None] * t, v[:, None] / w_safe * np.sin(w_safe * t))
    y = np.where(straight[:, None], 0.0, v[:, None] / w_safe * (1 - np.cos(w_safe * t)))
    h = np.where(straight[:, None], 0.0, w[:, None] * t)
    return np.stack([x, y, h], -1).astype(np.float32)


class ConstantTurnRateProducer(_ExtrapolatingProducer):
    """Encodes the constant-speed, constant-yaw-rate extrapolation of the ego history."""

    name = "constant_turn_rate"
    extrapolate = staticmethod(lambda h, v, n: constant_turn_rate(h, v, n))


def _batch_size(batch: Any) -> int:
    for name in ("future", "history", "speed"):
        if hasattr(batch, name):
            return len(getattr(batch, name))
    if isinstance(batch, (int, np.integer)):
        return int(batch)
    raise ConfigError("a batch needs 'future', 'history' or 'speed' (or pass the batch size)")


class MedoidProducer:
    """The memory's fixed cosine medoid for every scene (the paper's ablation row).

    The medoid maximises the summed cosine to all keys: ``argmax_i k_i · Σ_j k_j``, one pass
    over the keys, never an N×N matrix.
    """

    name = "medoid"

    def __init__(self, memory: Any) -> None:
        keys = memory.keys
        total = np.zeros(keys.shape[1], dtype=np.float64)
        for s in range(0, len(keys), 65536):
            total += keys[s : s + 65536].sum(0, dtype=np.float64)
        scores = np.concatenate(
            [keys[s : s + 65536] @ total.astype(np.float32) for s in range(0, len(keys), 65536)]
        )
        self.row = int(np.argmax(scores))
        self.id = int(memory.ids[self.row])
        self._key = np.asarray(keys[self.row], dtype=np.float32).reshape(memory.latent_shape)
        self.fingerprint = memory.fingerprint

    def produce(self, batch: Any) -> Query:
        n = _batch_size(batch)
        return Query(np.repeat(self._key[None], n, axis=0), self.fingerprint)


class RandomProducer:
    """A uniformly random memory entry per scene (numpy generator, seed 42): the floor."""

    name = "random"

    def __init__(self, memory: Any, seed: int = 42) -> None:
        self.memory = memory
        self.rng = np.random.default_rng(seed)

    def produce(self, batch: Any) -> Query:
        n = _batch_size(batch)
        rows = self.rng.integers(0, len(self.memory), size=n)
        keys = np.asarray(self.memory.keys[rows])
        return Query(keys.reshape(n, *self.memory.latent_shape), self.memory.fingerprint)
