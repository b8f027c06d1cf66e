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
    "from_config",
    "by_name",
    "NAMES",
    *_LAZY,
]


def from_config(config: dict) -> Encoder:
    """Rebuild an encoder from its ``config()`` (as recorded in a memory's header): the numpy
    encoders from their parameters, a learned one from its checkpoint."""
    from ..errors import ConfigError

    if not isinstance(config, dict) or "class" not in config:
        raise ConfigError(f"not an encoder configuration: {config!r:.120}")
    cls = config["class"]
    params = {k: v for k, v in config.items() if k not in ("class", "version", "latent_dim", "checkpoint")}
    if "channels" in params:
        params["channels"] = tuple(params["channels"])
    simple = {
        "trajmem.encoders.FourierEncoder": FourierEncoder,
        "trajmem.encoders.CoordinateEncoder": CoordinateEncoder,
    }
    if cls in simple:
        try:
            return simple[cls](**params)
        except TypeError as exc:  # an unknown or missing parameter
            raise ConfigError(f"invalid configuration for {cls}: {exc}") from None
    if cls == "trajmem.encoders.TrajectoryEncoder":
        if not config.get("checkpoint"):
            raise ConfigError("this TrajectoryEncoder was never saved: its configuration names no checkpoint")
        from .transformer import TrajectoryEncoder

        return TrajectoryEncoder.load(config["checkpoint"])
    raise ConfigError(f"unknown encoder class {cls!r}")


#: Names of the built-in encoders (the CLI's ``--encoder``); anything else is a checkpoint.
NAMES = ("fourier", "coordinate")


def by_name(name: str) -> Encoder:
    """The encoder ``name``: ``"fourier"``, ``"coordinate"``, or the directory of a saved
    :class:`TrajectoryEncoder` checkpoint."""
    if name == "fourier":
        return FourierEncoder()
    if name == "coordinate":
        return CoordinateEncoder()
    from .transformer import TrajectoryEncoder

    return TrajectoryEncoder.load(name)
