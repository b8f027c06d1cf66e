"""Semantic occlusion analysis: how much does masking given image regions move the intent?

For each sample, Δ = 1 − cos(Ẑ, Ẑ_masked) between the flattened predicted latents of the clean
frames and of the frames with the given regions blanked (on all four frames; history and
command unchanged), against the same for an equal-area random mask: the given mask shifted
cyclically by a random offset (numpy generator, seed 42), so area and shape are exactly those
of the given mask. Reported: mean Δ of each, their ratio, the share of samples where the
given mask moves the intent more, and, with a memory, the change of the selected (top-1)
trajectory per sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from trajmem.errors import ShapeError
from trajmem.trajectory import ade

from .intent import IntentBatch, IntentPredictor


@dataclass(frozen=True)
class OcclusionReport:
    delta_given: np.ndarray  # (B,)
    delta_random: np.ndarray  # (B,)
    mean_given: float
    mean_random: float
    ratio: float
    share_given_larger: float
    selected_change_m: np.ndarray | None  # (B,) ADE between top-1 trajectories, clean vs given mask
    selected_changed: np.ndarray | None  # (B,) bool: the top-1 memory id changed

    def as_dict(self) -> dict[str, Any]:
        return {
            "mean_delta_given": self.mean_given,
            "mean_delta_random": self.mean_random,
            "ratio": self.ratio,
            "share_given_larger": self.share_given_larger,
            "selected_change_m": None if self.selected_change_m is None else self.selected_change_m.tolist(),
        }


def random_like(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Equal-area random masks: each sample's ``(F, S, S)`` mask rolled by one random offset."""
    out = np.empty_like(masks)
    s_h, s_w = masks.shape[-2:]
    for b in range(len(masks)):
        dy, dx = int(rng.integers(0, s_h)), int(rng.integers(0, s_w))
        out[b] = np.roll(masks[b], (dy, dx), axis=(-2, -1))
    return out


def _flat_unit(z: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(z.flatten(1).float(), dim=1)


def occlusion_analysis(
    predictor: IntentPredictor,
    backbone: Any,
    pixels: torch.Tensor,
    masks: np.ndarray,
    history: np.ndarray,
    command: np.ndarray,
    *,
    memory: Any = None,
    seed: int = 42,
) -> OcclusionReport:
    """``pixels (B, F, 3, S, S)`` preprocessed frames, ``masks (B, F, S, S)`` bool (True: the
    region to blank, e.g. an agent's box), ``history (B, 4, 3)``, ``command (B,)``."""
    masks = np.asarray(masks, dtype=bool)
    if masks.shape != (pixels.shape[0], pixels.shape[1], pixels.shape[3], pixels.shape[4]):
        raise ShapeError(
            f"masks must be (B, F, S, S) = {tuple(pixels.shape[:2]) + tuple(pixels.shape[3:])}, "
            f"got {masks.shape}"
        )
    rng = np.random.default_rng(seed)
    rand = random_like(masks, rng)

    def latents(px: torch.Tensor) -> torch.Tensor:
        return predictor.predict(IntentBatch(history=history, command=command, scene=backbone.tokens(px)))

    def blank(m: np.ndarray) -> torch.Tensor:
        x = pixels.clone()
        x[torch.as_tensor(m)[:, :, None].expand_as(x)] = 0.0
        return x

    z0, zg, zr = latents(pixels), latents(blank(masks)), latents(blank(rand))
    u0 = _flat_unit(z0)
    dg = (1 - (u0 * _flat_unit(zg)).sum(1)).clamp_min(0).numpy()
    dr = (1 - (u0 * _flat_unit(zr)).sum(1)).clamp_min(0).numpy()
    change = changed = None
    if memory is not None:
        fp = predictor.trajectory_fingerprint
        r0 = memory.search(z0.numpy(), 1, fingerprint=fp)
        rg = memory.search(zg.numpy(), 1, fingerprint=fp)
        change = ade(r0.trajectories[:, 0], rg.trajectories[:, 0])
        changed = r0.ids[:, 0] != rg.ids[:, 0]
    mg, mr = float(dg.mean()), float(dr.mean())
    return OcclusionReport(
        delta_given=dg,
        delta_random=dr,
        mean_given=mg,
        mean_random=mr,
        ratio=mg / mr if mr > 0 else float("inf"),
        share_given_larger=float((dg > dr).mean()),
        selected_change_m=change,
        selected_changed=changed,
    )
