"""Fourier-feature encoder (non-learned baseline, numpy)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConfigError
from .base import NumpyEncoder


class FourierEncoder(NumpyEncoder):
    """One token per pose: ``sin`` and ``cos`` of ``2^k·π·c·scale`` for ``k < n_bands``.

    ``c`` runs over the channels read (default x, y, metres), ``scale`` is ``1/64`` as in the
    paper's coordinate encoding. ``D = 2 · n_bands · len(channels)``. Every token has norm
    ``√(n_bands · len(channels))``, so every trajectory, standstill included, has a finite
    unit-norm key.
    """

    def __init__(
        self,
        n_bands: int = 8,
        scale: float = 1.0 / 64.0,
        channels: tuple[str, ...] = ("x", "y"),
        normalization: str = "flat",
    ) -> None:
        if not isinstance(n_bands, (int, np.integer)) or isinstance(n_bands, bool) or n_bands < 1:
            raise ConfigError(f"n_bands must be a positive integer, got {n_bands!r}")
        if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
            raise ConfigError(f"scale must be a positive finite number, got {scale!r}")
        super().__init__(normalization, tuple(channels))
        self.n_bands = int(n_bands)
        self.scale = float(scale)

    @property
    def latent_dim(self) -> int:
        return 2 * self.n_bands * len(self.channels)

    def _params(self) -> dict[str, Any]:
        return {"n_bands": self.n_bands, "scale": self.scale}

    def _encode(self, values: np.ndarray) -> np.ndarray:
        freqs = np.pi * (2.0 ** np.arange(self.n_bands))  # (B,)
        arg = values[..., :, None] * self.scale * freqs  # (N, T, C, B)
        feats = np.concatenate([np.sin(arg), np.cos(arg)], axis=-1)  # (N, T, C, 2B)
        return feats.reshape(*values.shape[:2], self.latent_dim)
