"""The losses of the scorer and the gate.

The selection stage: the scene scorer (a ``trajmem.Reranker``), the feasibility gate (a
``trajmem.Gate``), their losses, and their training.

Scorer: candidate features (an MLP over the 8 poses, x/y divided by 64) and an ego adapter
(speed, command one-hot), then blocks of self-attention across the candidate set and
cross-attention to scene tokens (any scene-token backbone), with heads for NC, DAC, TTC, C, EP
and an aggregate. Loss ``L_comp + 0.5·L_rank``: ``L_comp`` is the binary cross-entropy of every
head against its label (labels in {0, 0.5, 1}; the aggregate against PDMS; candidates that fail
comfort weigh 5× in the C term), ``L_rank`` the listwise cross-entropy between the softmax of
the aggregate at temperature 0.05 and the uniform distribution over the near-optimal candidates
(PDMS within 0.02 of the best of the set).

Gate: the scorer's frozen candidate features, 7 kinematic features (ego speed, the first two
candidate speeds, signed and absolute initial speed mismatch, two finite-difference
accelerations), candidate-set self-attention, hidden 256, dropout 0.1; loss weighted BCE
(positive = failure, weight 8) + 0.3 × pairwise hinge ranking (margin 1.0) between failing and
passing candidates of a set. A candidate fails when it fails a multiplicative metric
(NC < 1 or DAC < 1).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from trajmem.errors import ShapeError

from .models import HEADS


# -- losses -------------------------------------------------------------------------------------
def scorer_loss(
    logits: torch.Tensor,
    labels: dict[str, torch.Tensor],
    *,
    temperature: float = 0.05,
    near: float = 0.02,
    comfort_weight: float = 5.0,
    rank_weight: float = 0.5,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``L_comp + 0.5·L_rank`` for ``logits (B, K, 6)`` and labels ``(B, K)`` per head + ``pdms``."""
    if logits.shape[-1] != len(HEADS) + 1:
        raise ShapeError(f"logits must be (B, K, {len(HEADS) + 1}), got {tuple(logits.shape)}")
    comp = logits.new_zeros(())
    for i, h in enumerate(HEADS):
        w = None
        if h == "c":
            w = torch.where(labels["c"] < 1.0, comfort_weight, 1.0)
        comp = comp + F.binary_cross_entropy_with_logits(logits[..., i], labels[h].float(), weight=w)
    comp = comp + F.binary_cross_entropy_with_logits(logits[..., -1], labels["pdms"].float())
    rank = ranking_loss(logits[..., -1], labels["pdms"], temperature=temperature, near=near)
    total = comp + rank_weight * rank
    return total, {"comp": float(comp.detach()), "rank": float(rank.detach()), "total": float(total.detach())}


def ranking_loss(
    agg_logits: torch.Tensor, pdms: torch.Tensor, *, temperature: float = 0.05, near: float = 0.02
) -> torch.Tensor:
    """Listwise cross-entropy: softmax of the predicted aggregate (probability, at
    ``temperature``) against the uniform distribution over candidates within ``near`` of the
    best PDMS of their set."""
    best = pdms.max(dim=1, keepdim=True).values
    target = (pdms >= best - near).float()
    target = target / target.sum(1, keepdim=True)
    logp = F.log_softmax(torch.sigmoid(agg_logits) / temperature, dim=1)
    return -(target * logp).sum(1).mean()


def gate_loss(
    logits: torch.Tensor,
    failure: torch.Tensor,
    *,
    pos_weight: float = 8.0,
    rank_weight: float = 0.3,
    margin: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted BCE (positive = failure) + ``0.3·`` pairwise hinge between failing and passing
    candidates of each set: ``max(0, margin − (logit_fail − logit_pass))``."""
    f = failure.float()
    bce = F.binary_cross_entropy_with_logits(logits, f, pos_weight=torch.tensor(pos_weight))
    diff = logits[:, :, None] - logits[:, None, :]  # (B, K, K): fail i vs pass j
    pairs = (f[:, :, None] > 0.5) & (f[:, None, :] < 0.5)
    hinge = F.relu(margin - diff)[pairs]
    rank = hinge.mean() if hinge.numel() else logits.new_zeros(())
    total = bce + rank_weight * rank
    return total, {"bce": float(bce.detach()), "rank": float(rank.detach()), "total": float(total.detach())}


def failures(labels: dict[str, torch.Tensor]) -> torch.Tensor:
    """Failure of a multiplicative metric: NC < 1 or DAC < 1."""
    return ((labels["nc"] < 1) | (labels["dac"] < 1)).float()
