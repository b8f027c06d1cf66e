"""An encoder as plain data — its configuration and, for learned ones, its weights — and rebuilt
from it elsewhere (a Dask worker), checked against the fingerprint the sender meant."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import FingerprintMismatchError


def encoder_spec(encoder: Any) -> dict[str, Any]:
    """The encoder as plain data: its configuration and (for learned ones) its weights."""
    weights = getattr(encoder, "encoder_weights", None)
    return {
        "config": encoder.config(),
        "weights": None if weights is None else {k: np.asarray(v) for k, v in weights().items()},
        "fingerprint": encoder.fingerprint,
    }


def encoder_from_spec(spec: dict[str, Any]) -> Any:
    """Rebuild the encoder on a worker and check that it is the one the client meant."""
    from . import from_config

    cfg = dict(spec["config"])
    enc: Any
    if spec.get("weights") is not None:
        from .transformer import TrajectoryEncoder, TrajectoryEncoderConfig

        model_cfg = {k: v for k, v in cfg.items() if k not in ("class", "version", "checkpoint")}
        enc = TrajectoryEncoder.from_weights(TrajectoryEncoderConfig.from_json(model_cfg), spec["weights"])
    else:
        enc = from_config(cfg)
    if enc.fingerprint != spec["fingerprint"]:
        raise FingerprintMismatchError(
            f"the encoder rebuilt on this worker has fingerprint {enc.fingerprint}, not the client's "
            f"{spec['fingerprint']}: versions of trajmem or torch differ between client and worker"
        )
    return enc
