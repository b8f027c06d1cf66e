"""Trajectory encoders: ``(N, T, 3|2)`` trajectories to ``(N, T, D)`` latents.

The non-learned encoders are numpy-only. The paper's learned ``TrajectoryEncoder`` (and
``TrajectoryEncoderConfig``, ``train_autoencoder``, ``TrainConfig``) need the ``torch`` extra
and are imported on first use, so ``import trajmem`` never needs torch.
"""

from .base import Encoder, NumpyEncoder, canonical_json, fingerprint_of
from .coordinate import CoordinateEncoder
from .fourier import FourierEncoder

_LAZY = {
    "TrajectoryEncoder": "transformer",
    "TrajectoryEncoderConfig": "transformer",
    "reconstruction_loss": "transformer",
    "train_autoencoder": "training",
    "TrainConfig": "training",
    "TrainResult": "training",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Encoder",
    "NumpyEncoder",
    "FourierEncoder",
    "CoordinateEncoder",
    "fingerprint_of",
    "canonical_json",
    *_LAZY,
]
