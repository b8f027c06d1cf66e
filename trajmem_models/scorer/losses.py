"""The scorer's ``L_comp + 0.5·L_rank`` and the gate's weighted BCE + 0.3 × pairwise hinge
(definitions: :mod:`trajmem_models.scorer`)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from trajmem.errors import ConfigError, ShapeError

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
    imitation_weight: float = 1.0,
    imitation_sigma: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``L_comp + 0.5·L_rank`` for ``logits (B, K, 6)`` and labels ``(B, K)`` per head + ``pdms``.

    ``logits (B, K, 7)`` (a scorer with ``imitation``): the sixth is the imitation logit, and
    ``imitation_weight ·`` the cross-entropy of its softmax over the set against
    ``softmax(−labels["l2"] / imitation_sigma)`` is added — ``labels["l2"] (B, K)``: each
    candidate's mean L2 distance (m) to the logged future (:func:`imitation_distances`)."""
    n = logits.shape[-1]
    if n not in (len(HEADS) + 1, len(HEADS) + 2):
        raise ShapeError(
            f"logits must be (B, K, {len(HEADS) + 1}) or (B, K, {len(HEADS) + 2}) with an imitation "
            f"logit, got {tuple(logits.shape)}"
        )
    comp = logits.new_zeros(())
    for i, h in enumerate(HEADS):
        w = None
        if h == "c":
            w = torch.where(labels["c"] < 1.0, comfort_weight, 1.0)
        comp = comp + F.binary_cross_entropy_with_logits(logits[..., i], labels[h].float(), weight=w)
    comp = comp + F.binary_cross_entropy_with_logits(logits[..., -1], labels["pdms"].float())
    rank = ranking_loss(logits[..., -1], labels["pdms"], temperature=temperature, near=near)
    total = comp + rank_weight * rank
    parts = {"comp": float(comp.detach()), "rank": float(rank.detach())}
    if n == len(HEADS) + 2:
        if "l2" not in labels:
            raise ConfigError(
                'a scorer with an imitation logit needs labels["l2"]: distances to the logged future'
            )
        if not imitation_sigma > 0:
            raise ConfigError(f"imitation_sigma must be > 0 m, got {imitation_sigma!r}")
        target = torch.softmax(-labels["l2"].float() / imitation_sigma, dim=1)
        im = -(target * F.log_softmax(logits[..., len(HEADS)], dim=1)).sum(1).mean()
        total = total + imitation_weight * im
        parts["imitation"] = float(im.detach())
    return total, {**parts, "total": float(total.detach())}


def imitation_distances(traj: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """``(B, K)`` mean L2 distance (m) over the horizon between candidates ``(B, K, T, 3)`` and
    the logged future ``(B, T, 3)`` (positions only)."""
    if (
        traj.dim() != 4
        or future.dim() != 3
        or traj.shape[0] != future.shape[0]
        or traj.shape[2:] != future.shape[1:]
    ):
        raise ShapeError(
            "need candidates (B, K, T, 3) and futures (B, T, 3), "
            f"got {tuple(traj.shape)} and {tuple(future.shape)}"
        )
    return torch.linalg.vector_norm(traj[..., :2] - future[:, None, :, :2], dim=-1).mean(-1)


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


#: What the gate learns to predict: ``"dac"`` (the paper's: leaving the drivable area) or
#: ``"nc+dac"`` (either multiplicative metric failing).
GATE_TARGETS = ("dac", "nc+dac")


def failures(labels: dict[str, torch.Tensor], target: str = "dac") -> torch.Tensor:
    """``(B, K)`` float: the gate's positives. ``target="dac"`` (the paper's gate): DAC < 1;
    ``"nc+dac"``: NC < 1 or DAC < 1."""
    if target == "dac":
        return (labels["dac"] < 1).float()
    if target == "nc+dac":
        return ((labels["nc"] < 1) | (labels["dac"] < 1)).float()
    raise ConfigError(f"gate target must be one of {GATE_TARGETS}, got {target!r}")
