"""The intent predictor's loss: ``0.1·SmoothL1(normalised) + 2.0·(1 − cos per token) + InfoNCE``.

- SmoothL1 (β = 1) between the per-token L2-normalised prediction and target, mean over all
  elements;
- token-wise cosine: mean over tokens and samples of ``1 − cos(ẑ_t, z_t)``;
- InfoNCE (τ = 0.07) on the flattened, L2-normalised latents: every prediction against every
  target of the (global) batch, its own target the positive. Targets identical to its own
  (standstill futures encode to one latent) are not negatives: they are masked out.
  Under ``torch.distributed`` the targets of all processes are gathered (they come from the
  frozen trajectory encoder and need no gradient), so every process contrasts against the
  global batch.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F

from trajmem.errors import ShapeError

#: Two targets whose flattened unit latents agree this closely count as identical.
IDENTICAL_COS = 1.0 - 1e-6


def gather_targets(targets: torch.Tensor) -> tuple[torch.Tensor, int]:
    """``(all targets (W·B, …), offset of this process's rows)``; the input itself alone when
    no process group is running."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return targets, 0
    parts = [torch.empty_like(targets) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, targets.detach().contiguous())
    return torch.cat(parts), dist.get_rank() * len(targets)


def info_nce(pred: torch.Tensor, target: torch.Tensor, *, tau: float = 0.07) -> torch.Tensor:
    """InfoNCE of ``pred (B, T, D)`` against the (gathered) ``target (B, T, D)``."""
    p = F.normalize(pred.flatten(1).float(), dim=1)
    t_local = F.normalize(target.flatten(1).float(), dim=1)
    t_all, offset = gather_targets(t_local)
    logits = p @ t_all.T / tau  # (B, W·B)
    own = torch.arange(len(p), device=p.device) + offset
    same = (t_local @ t_all.T) >= IDENTICAL_COS
    same[torch.arange(len(p)), own] = False  # the positive stays
    logits = logits.masked_fill(same, float("-inf"))
    return F.cross_entropy(logits, own)


def intent_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    tau: float = 0.07,
    w_smooth: float = 0.1,
    w_cos: float = 2.0,
    w_nce: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its terms for predictions and targets ``(B, T, D)``."""
    if pred.shape != target.shape or pred.dim() != 3:
        raise ShapeError(
            f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} must be one (B, T, D)"
        )
    pn = F.normalize(pred.float(), dim=-1)
    tn = F.normalize(target.float(), dim=-1)
    smooth = F.smooth_l1_loss(pn, tn)
    cos = (1.0 - (pn * tn).sum(-1)).mean()
    nce = info_nce(pred, target, tau=tau)
    total = w_smooth * smooth + w_cos * cos + w_nce * nce
    parts = {"smooth_l1": smooth, "cos": cos, "info_nce": nce, "total": total}
    return total, {k: float(v.detach()) for k, v in parts.items()}
