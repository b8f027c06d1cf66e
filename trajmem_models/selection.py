"""The selection stage: the scene scorer (a ``trajmem.Reranker``), the feasibility gate (a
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

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from trajmem.errors import ConfigError, ShapeError

HEADS = ("nc", "dac", "ttc", "c", "ep")


@dataclass
class SelectionContext:
    """What the scorer and gate see besides the candidates: ``speed (B,)`` m/s, ``command
    (B,)`` int, ``scene (B, N, D)`` scene tokens (torch)."""

    speed: Any
    command: Any
    scene: Any


@dataclass(frozen=True)
class ScorerConfig:
    scene_dim: int = 128
    width: int = 128
    depth: int = 2
    heads: int = 4
    dropout: float = 0.1
    horizon: int = 8


def _candidate_inputs(traj: torch.Tensor) -> torch.Tensor:
    """``(B, K, 8, 3)`` → ``(B, K, 32)``: x/64, y/64, cos and sin of the heading."""
    xy = traj[..., :2] / 64.0
    h = traj[..., 2:3]
    return torch.cat([xy, torch.cos(h), torch.sin(h)], -1).flatten(2)


def kinematic_features(traj: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """The gate's 7 features ``(B, K, 7)``: ego speed, first two candidate speeds, signed and
    absolute initial speed mismatch, two finite-difference accelerations (SI units / 10)."""
    p = torch.cat([torch.zeros_like(traj[..., :1, :2]), traj[..., :2, :2]], dim=-2)
    v = torch.linalg.vector_norm(p[..., 1:, :] - p[..., :-1, :], dim=-1) / 0.5  # (B, K, 2)
    ego = speed[:, None].expand_as(v[..., 0])
    mism = v[..., 0] - ego
    feats = [ego, v[..., 0], v[..., 1], mism, mism.abs(), mism / 0.5, (v[..., 1] - v[..., 0]) / 0.5]
    return torch.stack(feats, -1) / 10.0


class SceneScorer(nn.Module):
    """``score(candidates, context)`` → ``(B, K)`` predicted PDMS (a ``trajmem.Reranker``)."""

    def __init__(self, cfg: ScorerConfig = ScorerConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.cand = nn.Sequential(nn.Linear(4 * cfg.horizon, w), nn.GELU(), nn.Linear(w, w))
        self.ego_adapter = nn.Sequential(nn.Linear(1 + 4, w), nn.GELU(), nn.Linear(w, w))
        self.scene_in = nn.Sequential(nn.LayerNorm(cfg.scene_dim), nn.Linear(cfg.scene_dim, w))
        layer = nn.TransformerDecoderLayer(
            w, cfg.heads, 4 * w, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerDecoder(layer, cfg.depth)
        self.norm = nn.LayerNorm(w)
        self.heads = nn.Linear(w, len(HEADS) + 1)

    def features(self, traj: torch.Tensor, ctx: SelectionContext) -> torch.Tensor:
        """Candidate features ``(B, K, width)`` after the attention blocks."""
        speed = torch.as_tensor(np.asarray(ctx.speed), dtype=torch.float32)
        command = torch.as_tensor(np.asarray(ctx.command)).long()
        if traj.dim() != 4 or traj.shape[-2:] != (self.cfg.horizon, 3):
            raise ShapeError(f"candidates must be (B, K, {self.cfg.horizon}, 3), got {tuple(traj.shape)}")
        if speed.shape != (len(traj),) or not torch.isfinite(speed).all():
            raise ConfigError(
                f"context speed must be (B,) = ({len(traj)},) finite m/s, got {tuple(speed.shape)}"
            )
        if command.shape != (len(traj),) or (command < 0).any() or (command > 3).any():
            raise ConfigError(f"context command must be (B,) ints in 0..3, got {command.tolist()}")
        cmd = F.one_hot(command, 4).float()
        ego = self.ego_adapter(torch.cat([speed[:, None] / 10.0, cmd], -1))
        x = self.cand(_candidate_inputs(traj)) + ego[:, None]
        mem = self.scene_in(torch.as_tensor(ctx.scene).float())
        return self.norm(self.blocks(x, mem))

    def forward(self, traj: torch.Tensor, ctx: SelectionContext) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits (B, K, 6), features (B, K, width))``; logits of NC, DAC, TTC, C, EP, aggregate."""
        f = self.features(traj, ctx)
        return self.heads(f), f

    @torch.no_grad()
    def score(self, candidates: Any, context: SelectionContext) -> np.ndarray:
        self.eval()
        traj = torch.as_tensor(np.asarray(candidates.trajectories), dtype=torch.float32)
        logits, _ = self(traj, context)
        return torch.sigmoid(logits[..., -1]).numpy().astype(np.float64)


class FeasibilityGate(nn.Module):
    """``failure_probability(candidates, context)`` → ``(B, K)`` (a ``trajmem.Gate``), on the
    frozen features of a trained scorer."""

    def __init__(self, scorer: SceneScorer, hidden: int = 256, heads: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.scorer = scorer
        for p in self.scorer.parameters():
            p.requires_grad_(False)
        self.inp = nn.Linear(scorer.cfg.width + 7, hidden)
        layer = nn.TransformerEncoderLayer(
            hidden, heads, 2 * hidden, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.attn = nn.TransformerEncoder(layer, 1, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, 1))

    def forward(self, traj: torch.Tensor, ctx: SelectionContext) -> torch.Tensor:
        self.scorer.eval()
        with torch.no_grad():
            f = self.scorer.features(traj, ctx)
        kin = kinematic_features(traj, torch.as_tensor(np.asarray(ctx.speed), dtype=torch.float32))
        return self.out(self.attn(self.inp(torch.cat([f, kin], -1))))[..., 0]  # logits (B, K)

    @torch.no_grad()
    def failure_probability(self, candidates: Any, context: SelectionContext) -> np.ndarray:
        self.eval()
        traj = torch.as_tensor(np.asarray(candidates.trajectories), dtype=torch.float32)
        return torch.sigmoid(self(traj, context)).numpy().astype(np.float64)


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


def failures(labels: dict[str, torch.Tensor]) -> torch.Tensor:
    """Failure of a multiplicative metric: NC < 1 or DAC < 1."""
    return ((labels["nc"] < 1) | (labels["dac"] < 1)).float()


def train_gate(
    scorer: SceneScorer,
    train: SelectionData,
    val: SelectionData,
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


def save_module(module: nn.Module, directory: str | Path, meta: dict[str, Any]) -> Path:
    """safetensors weights + JSON config (no pickle)."""
    from safetensors.torch import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(d / "model.safetensors"))
    (d / "config.json").write_text(json.dumps(meta, indent=1, default=str))
    return d


def load_scorer(directory: str | Path) -> SceneScorer:
    from safetensors.torch import load_file

    d = Path(directory)
    if not (d / "config.json").exists():
        raise ConfigError(f"{str(d)!r} is not a scorer checkpoint")
    meta = json.loads((d / "config.json").read_text())
    model = SceneScorer(ScorerConfig(**meta["config"]))
    model.load_state_dict(load_file(str(d / "model.safetensors")))
    return model


def load_gate(directory: str | Path, scorer: SceneScorer) -> FeasibilityGate:
    """A gate saved by :func:`save_module` on top of ``scorer`` (its frozen features)."""
    from safetensors.torch import load_file

    d = Path(directory)
    if not (d / "config.json").exists() or not (d / "model.safetensors").exists():
        raise ConfigError(f"{str(d)!r} is not a gate checkpoint (config.json + model.safetensors)")
    meta = json.loads((d / "config.json").read_text())
    gate = FeasibilityGate(scorer, hidden=int(meta.get("hidden", 256)))
    gate.load_state_dict(load_file(str(d / "model.safetensors")))
    return gate
