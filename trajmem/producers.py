"""Query producers: the baselines that turn scene inputs into a :class:`~trajmem.query.Query`
(oracle, constant velocity, constant turn rate, medoid, random), and their registry by name.

A producer is anything with ``produce(batch) -> Query`` (:class:`~trajmem.query.QueryProducer`);
a learned intent predictor (``trajmem_models``) is one too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from ._validate import check_finite
from .errors import ConfigError, ShapeError
from .query import Query, QueryProducer

__all__ = [
    "QueryProducer",
    "OracleProducer",
    "ConstantVelocityProducer",
    "ConstantTurnRateProducer",
    "MedoidProducer",
    "RandomProducer",
    "constant_velocity",
    "constant_turn_rate",
    "PRODUCERS",
    "by_name",
]


class _Scenes(Protocol):
    """Scene inputs of the baseline producers: ``future (B, T, 3)`` (oracle),
    ``history (B, 4, 3)`` (t−1.5 … t) and ``speed (B,)`` m/s (constant velocity)."""

    future: np.ndarray
    history: np.ndarray
    speed: np.ndarray


def _encode_query(encoder: Any, trajectories: np.ndarray) -> Query:
    return Query(encoder.encode(trajectories), encoder.fingerprint)


# One convention for every baseline producer: it is built from what it draws on — an encoder
# for those that encode a trajectory (oracle, constant velocity, constant turn rate), the memory
# for those that draw a key from it (medoid, random) — and refuses anything else by name.
def _check_encoder(producer: str, encoder: Any) -> Any:
    if not (hasattr(encoder, "encode") and hasattr(encoder, "fingerprint")):
        hint = (
            " (that is a memory: pass its encoder, e.g. trajmem.encoders.from_config(memory.encoder_config))"
            if hasattr(encoder, "keys") and hasattr(encoder, "search")
            else ""
        )
        raise ConfigError(
            f"{producer} encodes a trajectory: it needs an encoder (encode() and fingerprint), "
            f"got {type(encoder).__name__}{hint}"
        )
    return encoder


def _check_memory(producer: str, memory: Any) -> Any:
    if not (hasattr(memory, "keys") and hasattr(memory, "latent_shape") and hasattr(memory, "fingerprint")):
        raise ConfigError(
            f"{producer} draws keys from a memory: it needs a TrajectoryMemory, got {type(memory).__name__}"
        )
    return memory


def _scene_array(producer: str, batch: Any, name: str) -> np.ndarray:
    """``batch.<name>`` of a scene batch, or a clear error naming what the producer needs."""
    if not hasattr(batch, name):
        raise ConfigError(
            f"{producer} needs scenes with {name!r} (trajmem.data.Windows, a trajmem.synth set), "
            f"got {type(batch).__name__}"
        )
    return np.asarray(getattr(batch, name))


class OracleProducer:
    """Encodes the ground-truth future: the ceiling of any query producer. ``produce`` takes
    scenes with ``future`` or the futures themselves ``(B, T, 3|2)``."""

    name = "oracle"

    def __init__(self, encoder: Any) -> None:
        self.encoder = _check_encoder("OracleProducer", encoder)

    def produce(self, batch: _Scenes | np.ndarray) -> Query:
        if isinstance(batch, np.ndarray):
            return _encode_query(self.encoder, batch)
        return _encode_query(self.encoder, _scene_array("OracleProducer", batch, "future"))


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
        self.encoder = _check_encoder(type(self).__name__, encoder)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ConfigError(f"horizon must be a positive integer, got {horizon!r}")
        self.horizon = int(horizon)

    @staticmethod
    def extrapolate(history: np.ndarray, speed: np.ndarray | None, horizon: int) -> np.ndarray:
        raise NotImplementedError

    def produce(self, batch: _Scenes) -> Query:
        who = type(self).__name__
        if getattr(batch, "has_history", True) is False:
            raise ConfigError(
                f"{who} ({self.name}) extrapolates the ego history, and these scenes have none "
                "(bare trajectories: a trajectory .npy or trajectory set): use the oracle producer "
                "(--producer oracle), or scenes with history (a windows .npz, trajmem.data.Windows)"
            )
        history = _scene_array(who, batch, "history")
        future = self.extrapolate(history, getattr(batch, "speed", None), self.horizon)
        return _encode_query(self.encoder, future)


class ConstantVelocityProducer(_ExtrapolatingProducer):
    """Encodes the constant-velocity extrapolation of the ego history."""

    name = "constant_velocity"
    extrapolate = staticmethod(constant_velocity)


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
    extrapolate = staticmethod(constant_turn_rate)


def _batch_size(batch: Any) -> int:
    for name in ("future", "history", "speed"):
        if hasattr(batch, name):
            return len(getattr(batch, name))
    if isinstance(batch, (int, np.integer)) and not isinstance(batch, bool):
        return int(batch)
    if isinstance(batch, np.ndarray) and batch.ndim >= 1:
        return len(batch)
    raise ConfigError(
        f"a batch needs 'future', 'history' or 'speed' (or pass the batch size), got {type(batch).__name__}"
    )


class MedoidProducer:
    """The memory's fixed cosine medoid for every scene (the paper's ablation row).

    The medoid maximises the summed cosine to all keys: ``argmax_i k_i · Σ_j k_j``, one pass
    over the keys, never an N×N matrix.
    """

    name = "medoid"

    def __init__(self, memory: Any) -> None:
        _check_memory("MedoidProducer", memory)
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
        self.memory = _check_memory("RandomProducer", memory)
        self.rng = np.random.default_rng(seed)

    def produce(self, batch: Any) -> Query:
        n = _batch_size(batch)
        rows = self.rng.integers(0, len(self.memory), size=n)
        keys = np.asarray(self.memory.keys[rows])
        return Query(keys.reshape(n, *self.memory.latent_shape), self.memory.fingerprint)


#: Names of the baseline producers (the CLI's ``--producer``).
PRODUCERS = ("oracle", "constant_velocity", "constant_turn_rate", "medoid", "random")


def by_name(name: str, encoder: Any, memory: Any = None) -> QueryProducer:
    """The baseline producer ``name`` (:data:`PRODUCERS`) for ``encoder``; ``medoid`` and
    ``random`` draw from ``memory`` (a single memory)."""
    if name in ("medoid", "random") and memory is None:
        raise ConfigError(f"the {name} producer needs a single memory, not a sharded one")
    makers: dict[str, Callable[[], QueryProducer]] = {
        "oracle": lambda: OracleProducer(encoder),
        "constant_velocity": lambda: ConstantVelocityProducer(encoder),
        "constant_turn_rate": lambda: ConstantTurnRateProducer(encoder),
        "medoid": lambda: MedoidProducer(memory),
        "random": lambda: RandomProducer(memory),
    }
    if name not in makers:
        raise ConfigError(f"unknown producer {name!r}: use one of {', '.join(PRODUCERS)}")
    return makers[name]()
