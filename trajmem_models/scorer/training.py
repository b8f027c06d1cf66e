"""Training the scorer and the gate: AdamW, the two-phase schedule, the state of best
validation kept (:func:`train_scorer`, :func:`train_gate`)."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from .losses import failures, gate_loss, scorer_loss
from .models import FeasibilityGate, SceneScorer, ScorerConfig, SelectionContext


# -- training -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SelectionTrainConfig:
    steps: int = 400
    batch_size: int = 16
    lr: float = 3e-4
    ego_lr: float = 1e-4
    weight_decay: float = 1e-2
    warm_fraction: float = 0.6  # phase 1: warm-up then constant; phase 2: cosine decay to 10 %
    clip: float = 1.0
    eval_every: int = 50
    seed: int = 42


def two_phase(step: int, total: int, warm_fraction: float) -> float:
    """The learning-rate factor: linear warm-up over 5 % of the steps, constant to
    ``warm_fraction``, then cosine decay to 0.1."""
    w = max(1, int(0.05 * total))
    if step < w:
        return (step + 1) / w
    p1 = int(warm_fraction * total)
    if step < p1:
        return 1.0
    x = (step - p1) / max(1, total - p1)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * x))


@dataclass
class SelectionData:
    """Candidate sets ``traj (B, K, 8, 3)``, labels ``(B, K)`` per field, context arrays."""

    traj: torch.Tensor
    labels: dict[str, torch.Tensor]
    speed: torch.Tensor
    command: torch.Tensor
    scene: torch.Tensor

    def ctx(self, idx) -> SelectionContext:
        return SelectionContext(speed=self.speed[idx], command=self.command[idx], scene=self.scene[idx])

    def __len__(self) -> int:
        return len(self.traj)


@torch.no_grad()
def selected_pdms(scores: np.ndarray, pdms: np.ndarray) -> float:
    """Mean true PDMS of the argmax candidate of each set."""
    return float(pdms[np.arange(len(scores)), scores.argmax(1)].mean())


def train_scorer(
    train: SelectionData,
    val: SelectionData,
    *,
    cfg: ScorerConfig,
    tc: SelectionTrainConfig = SelectionTrainConfig(),
    progress: bool = True,
) -> tuple[SceneScorer, dict[str, Any]]:
    """Train the scorer; the state of best validation selected PDMS is kept."""
    torch.manual_seed(tc.seed)
    model = SceneScorer(cfg)
    ego = list(model.ego_adapter.parameters())
    ego_ids = {id(p) for p in ego}
    opt = torch.optim.AdamW(
        [
            {"params": [p for p in model.parameters() if id(p) not in ego_ids], "lr": tc.lr},
            {"params": ego, "lr": tc.ego_lr},
        ],
        weight_decay=tc.weight_decay,
    )
    base = [g["lr"] for g in opt.param_groups]

    def evaluate() -> float:
        model.eval()
        with torch.no_grad():
            logits, _ = model(val.traj, val.ctx(slice(None)))
        return selected_pdms(torch.sigmoid(logits[..., -1]).numpy(), val.labels["pdms"].numpy())

    def batch_loss(idx):
        logits, _ = model(train.traj[idx], train.ctx(idx))
        return scorer_loss(logits, {k: v[idx] for k, v in train.labels.items()})[0]

    def schedule(step: int) -> None:
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = lr * two_phase(step, tc.steps, tc.warm_fraction)

    fit = _fit(
        model,
        list(model.parameters()),
        opt,
        batch_loss,
        evaluate,
        len(train),
        tc,
        "train-scorer",
        progress,
        schedule,
    )
    return model, {
        "val_selected_pdms": fit["best"],
        "initial": fit["initial"],
        "best_step": fit["best_step"],
        "seconds": fit["seconds"],
        **asdict(tc),
    }


def _fit(
    module: nn.Module,
    params: list,
    opt,
    batch_loss,
    evaluate,
    n_train: int,
    tc: SelectionTrainConfig,
    desc: str,
    progress: bool,
    schedule=None,
) -> dict[str, Any]:
    """The loop both selection models share: seeded batches, clipping, periodic validation, and
    the state of best validation score restored at the end."""
    rng = np.random.default_rng(tc.seed)
    best = init = evaluate()
    best_state, best_step = {k: v.clone() for k, v in module.state_dict().items()}, 0
    t0 = time.perf_counter()
    for step in tqdm(range(tc.steps), desc=desc, disable=not progress):
        if schedule is not None:
            schedule(step)
        module.train()
        idx = torch.as_tensor(rng.choice(n_train, size=min(tc.batch_size, n_train), replace=False))
        loss = batch_loss(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, tc.clip)
        opt.step()
        if (step + 1) % tc.eval_every == 0 or step + 1 == tc.steps:
            v = evaluate()
            if v > best:
                best, best_step = v, step + 1
                best_state = {k: t.clone() for k, t in module.state_dict().items()}
    module.load_state_dict(best_state)
    return {"best": best, "initial": init, "best_step": best_step, "seconds": time.perf_counter() - t0}


def train_gate(
    scorer: SceneScorer,
    train: SelectionData,
    val: SelectionData,
    *,
    tau: float = 0.2,
    tc: SelectionTrainConfig = SelectionTrainConfig(lr=3e-4, weight_decay=1e-3),
    progress: bool = True,
) -> tuple[FeasibilityGate, dict[str, Any]]:
    """Train the gate (AdamW lr 3e-4, weight decay 1e-3, clipping 1.0); the state of best
    validation recall of failures at ``tau`` plus utility (mean PDMS of the candidates kept) is kept."""
    torch.manual_seed(tc.seed)
    gate = FeasibilityGate(scorer)
    params = [p for p in gate.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    fv = failures(val.labels).numpy()

    def evaluate() -> float:
        gate.eval()
        with torch.no_grad():
            p = torch.sigmoid(gate(val.traj, val.ctx(slice(None)))).numpy()
        rejected = p > tau
        recall = (rejected & (fv > 0)).sum() / max(1, (fv > 0).sum())
        kept = ~rejected
        utility = (val.labels["pdms"].numpy() * kept).sum() / max(1, kept.sum())
        return float(recall + utility)

    def batch_loss(idx):
        logits = gate(train.traj[idx], train.ctx(idx))
        return gate_loss(logits, failures({k: v[idx] for k, v in train.labels.items()}))[0]

    fit = _fit(gate, params, opt, batch_loss, evaluate, len(train), tc, "train-gate", progress)
    return gate, {
        "val_recall_plus_utility": fit["best"],
        "best_step": fit["best_step"],
        "seconds": fit["seconds"],
    }
