"""Coordinate encoder (non-learned baseline, numpy)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConfigError
from .base import NumpyEncoder


class CoordinateEncoder(NumpyEncoder):
    """One token per pose: the channels read times ``scale``, then a constant channel.

    ``D = len(channels) + 1``. The constant makes the key of a standstill trajectory finite and
    of unit norm, and makes the cosine sensitive to the length of a trajectory, not only to
    its direction.
    """

    def __init__(
        self,
        scale: float = 1.0 / 64.0,
        constant: float = 1.0,
        channels: tuple[str, ...] = ("x", "y"),
        normalization: str = "flat",
    ) -> None:
        for name, v in (("scale", scale), ("constant", constant)):
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {v!r}")
        super().__init__(normalization, tuple(channels))
        self.scale = float(scale)
        self.constant = float(constant)

    @property
    def latent_dim(self) -> int:
        return len(self.channels) + 1

    def _params(self) -> dict[str, Any]:
        return {"scale": self.scale, "constant": self.constant}

    def _encode(self, values: np.ndarray) -> np.ndarray:
        const = np.full((*values.shape[:2], 1), self.constant)
        return np.concatenate([values * self.scale, const], axis=-1)
