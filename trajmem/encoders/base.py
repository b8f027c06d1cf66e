"""The encoder protocol and fingerprints.

An encoder maps trajectories ``(N, T, 3|2)`` to latents ``(N, T, D)`` float32. Its
``fingerprint`` is the SHA-256 of a canonical JSON of its configuration (class, implementation
version, channels read, coordinate scale, normalisation, sizes) and of the bytes of every
weight, so that a memory and a query built by different encoders can never be mixed.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
from tqdm.auto import tqdm

from .._progress import bar_disable
from ..errors import ConfigError, ShapeError
from ..keys import normalize
from ..trajectory import as_trajectories

CHANNELS = ("x", "y", "heading")


@runtime_checkable
class Encoder(Protocol):
    """What :meth:`trajmem.TrajectoryMemory.build` needs from an encoder."""

    @property
    def fingerprint(self) -> str: ...

    @property
    def normalization(self) -> str: ...

    @property
    def latent_dim(self) -> int: ...

    def config(self) -> dict[str, Any]: ...

    def encode(self, trajectories: np.ndarray) -> np.ndarray: ...


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: equal configurations give equal bytes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def fingerprint_of(config: Mapping[str, Any], weights: Mapping[str, Any] | None = None) -> str:
    """``sha256:<hex>`` of the canonical JSON of ``config`` and of every weight's bytes.

    Weights (numpy arrays, or anything ``np.asarray`` takes) are hashed in name order with
    their dtype and shape, so a renamed, reshaped or changed weight changes the fingerprint.
    """
    h = hashlib.sha256()
    h.update(b"trajmem-encoder\0")
    h.update(canonical_json(dict(config)).encode())
    weights = weights or {}
    for name in sorted(weights):
        arr = np.ascontiguousarray(np.asarray(weights[name]))
        h.update(b"\0" + name.encode() + b"\0" + str(arr.dtype).encode())
        h.update(canonical_json(list(arr.shape)).encode())
        h.update(arr.tobytes())
    return "sha256:" + h.hexdigest()


class NumpyEncoder:
    """Base of the non-learned encoders: numpy only, deterministic, no weights."""

    version = 1

    def __init__(self, normalization: str, channels: tuple[str, ...]) -> None:
        from ..keys import check_normalization

        self._normalization = check_normalization(normalization)
        bad = [c for c in channels if c not in CHANNELS]
        if bad or not channels or len(set(channels)) != len(channels):
            from ..errors import ConfigError

            raise ConfigError(f"channels must be distinct names from {CHANNELS}, got {channels!r}")
        self.channels = tuple(channels)

    @property
    def normalization(self) -> str:
        return self._normalization

    @property
    def latent_dim(self) -> int:
        raise NotImplementedError

    def _params(self) -> dict[str, Any]:
        raise NotImplementedError

    def config(self) -> dict[str, Any]:
        """The configuration that defines this encoder (and its fingerprint)."""
        return {
            "class": f"trajmem.encoders.{type(self).__name__}",
            "version": self.version,
            "channels": list(self.channels),
            "normalization": self._normalization,
            "latent_dim": self.latent_dim,
            **self._params(),
        }

    @property
    def fingerprint(self) -> str:
        return fingerprint_of(self.config())

    def _channels(self, traj: np.ndarray) -> np.ndarray:
        idx = [CHANNELS.index(c) for c in self.channels]
        return traj[..., idx].astype(np.float64)

    def _encode(self, values: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def encode(self, trajectories: object) -> np.ndarray:
        """Latents ``(N, T, D)`` float32 of trajectories ``(N, T, 3)`` or ``(N, T, 2)``."""
        traj = as_trajectories(trajectories)
        return np.ascontiguousarray(self._encode(self._channels(traj)), dtype=np.float32)

    def keys(self, trajectories: object) -> np.ndarray:
        """Unit-norm retrieval keys ``(N, T·D)`` float32."""
        lat = self.encode(trajectories)
        return normalize(lat, self._normalization, lat.shape[1:])

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self._params().items())
        return f"{type(self).__name__}({params}, normalization={self._normalization!r})"


def encode_batched(encoder: Encoder, traj: np.ndarray, batch_size: int, progress: bool) -> np.ndarray:
    """Latents ``(N, T, D)`` float32 of trajectories ``traj (N, T, 3)`` from ``encoder``, in
    batches of ``batch_size`` rows (a tqdm bar unless ``progress=False``)."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")
    parts = []
    with tqdm(
        total=len(traj), desc="encoding", unit="traj", disable=bar_disable(progress), leave=False
    ) as bar:
        for start in range(0, len(traj), batch_size):
            lat = np.asarray(encoder.encode(traj[start : start + batch_size]), dtype=np.float32)
            if lat.ndim != 3 or len(lat) != len(traj[start : start + batch_size]):
                raise ShapeError(f"the encoder must return latents (N, T, D), got shape {lat.shape}")
            parts.append(lat)
            bar.update(len(lat))
    return np.concatenate(parts)


def encode_keys(
    encoder: Encoder, traj: np.ndarray, batch_size: int, progress: bool
) -> tuple[np.ndarray, tuple[int, int]]:
    """Read-only unit keys ``(N, T·D)`` float32 of ``traj (N, T, 3)`` and the latent shape
    ``(T, D)``: each batch's latents are normalised (``encoder.normalization``) straight into one
    key matrix, so the peak is the keys plus one batch (no list of latents, no second copy)."""
    from ..keys import normalize

    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")
    n = len(traj)
    out: np.ndarray | None = None
    shape = (0, 0)
    with tqdm(total=n, desc="encoding", unit="traj", disable=bar_disable(progress), leave=False) as bar:
        for start in range(0, n, batch_size):
            part = traj[start : start + batch_size]
            lat = np.asarray(encoder.encode(part), dtype=np.float32)
            if lat.ndim != 3 or len(lat) != len(part) or (out is not None and lat.shape[1:] != shape):
                want = "(N, T, D)" if out is None else f"(N, {shape[0]}, {shape[1]}) like the first batch"
                raise ShapeError(f"the encoder must return latents {want}, got shape {lat.shape}")
            if out is None:
                shape = (int(lat.shape[1]), int(lat.shape[2]))
                out = np.empty((n, shape[0] * shape[1]), np.float32)
            out[start : start + len(lat)] = normalize(
                lat, encoder.normalization, shape, name="latents", row_offset=start
            )
            bar.update(len(lat))
    if out is None:
        raise ShapeError("no trajectories to encode")
    out.setflags(write=False)
    return out, shape
