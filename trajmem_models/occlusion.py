"""Semantic occlusion analysis: how much does masking given image regions move the intent?

For each sample, Δ = 1 − cos(Ẑ, Ẑ_masked) between the flattened predicted latents of the clean
frames and of the frames with the given regions blanked (on all four frames; history and
command unchanged), against the same for random masks of equal area: per sample and frame an
independently placed rectangle of random aspect ratio (0.3–3.3) holding exactly as many pixels
as the given mask of that frame (numpy generator, seed 42). Reported: mean Δ of each, their
ratio, the share of samples where the given mask moves the intent more, and, with a memory, the
change of the selected trajectory per sample — the top-1 retrieval's, and with a scorer and/or
a gate the final selection's after them (``trajmem.select``), as the planner would drive it.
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
    selected_change_m: np.ndarray | None  # (B,) ADE between the selected trajectories, clean vs given
    selected_changed: np.ndarray | None  # (B,) bool: the selected memory id changed
    top1_change_m: np.ndarray | None = None  # (B,) the same for the top-1 retrieval alone

    def as_dict(self) -> dict[str, Any]:
        return {
            "mean_delta_given": self.mean_given,
            "mean_delta_random": self.mean_random,
            "ratio": self.ratio,
            "share_given_larger": self.share_given_larger,
            "selected_change_m": None if self.selected_change_m is None else self.selected_change_m.tolist(),
            "top1_change_m": None if self.top1_change_m is None else self.top1_change_m.tolist(),
        }


def random_like(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random masks of equal area, drawn independently: for every sample and frame of
    ``masks (B, F, S, S)`` a rectangle of random aspect ratio (log-uniform in 0.3–3.3) at a
    uniform position, filled in raster order with exactly as many pixels as the given mask."""
    out = np.zeros_like(masks, dtype=bool)
    s_h, s_w = masks.shape[-2:]
    for b in range(masks.shape[0]):
        for f in range(masks.shape[1]):
            area = int(masks[b, f].sum())
            if area == 0:
                continue
            ratio = float(np.exp(rng.uniform(np.log(0.3), np.log(3.3))))
            h = int(np.clip(round(np.sqrt(area * ratio)), 1, s_h))
            w = int(np.clip(-(-area // h), 1, s_w))
            h = int(np.clip(-(-area // w), 1, s_h))  # a wide box at the edge: taller instead
            top, left = int(rng.integers(0, s_h - h + 1)), int(rng.integers(0, s_w - w + 1))
            box = np.zeros(h * w, bool)
            box[:area] = True
            out[b, f, top : top + h, left : left + w] = box.reshape(h, w)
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
    scorer: Any = None,
    gate: Any = None,
    context: Any = None,
    k: int = 300,
    tau: float = 0.2,
    seed: int = 42,
) -> OcclusionReport:
    """``pixels (B, F, 3, S, S)`` preprocessed frames, ``masks (B, F, S, S)`` bool (True: the
    region to blank, e.g. an agent's box), ``history (B, 4, 3)``, ``command (B,)``. With a
    ``memory``, the selected trajectories too: the top-1 retrieval's, and with a ``scorer``
    (a ``Reranker``) and/or a ``gate`` (a ``Gate``, threshold ``tau``) over the top-``k``, the
    final selection's; ``context`` is what they read (a ``SelectionContext``)."""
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
    change = changed = top1 = None
    if memory is not None:
        import trajmem

        fp = predictor.trajectory_fingerprint
        kk = min(int(k), len(memory)) if (scorer is not None or gate is not None) else 1
        r0 = memory.search(z0.numpy(), kk, fingerprint=fp)
        rg = memory.search(zg.numpy(), kk, fingerprint=fp)
        top1 = ade(r0.trajectories[:, 0], rg.trajectories[:, 0])

        def chosen(res: Any) -> Any:
            scores = None if scorer is None else scorer.score(res, context)
            probs = None if gate is None else gate.failure_probability(res, context)
            return trajmem.select(res, scores=scores, failure_probability=probs, tau=tau)

        s0, sg = chosen(r0), chosen(rg)
        change = ade(s0.trajectories, sg.trajectories)
        changed = s0.ids != sg.ids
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
        top1_change_m=top1,
    )
