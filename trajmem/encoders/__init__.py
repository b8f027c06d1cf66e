"""Trajectory encoders: ``(N, T, 3|2)`` trajectories to ``(N, T, D)`` latents.

The non-learned encoders are numpy-only. The paper's learned ``TrajectoryEncoder`` needs the
``torch`` extra and is imported on first use.
"""

from .base import Encoder, NumpyEncoder, canonical_json, fingerprint_of
from .coordinate import CoordinateEncoder
from .fourier import FourierEncoder

__all__ = [
    "Encoder",
    "NumpyEncoder",
    "FourierEncoder",
    "CoordinateEncoder",
    "fingerprint_of",
    "canonical_json",
]
