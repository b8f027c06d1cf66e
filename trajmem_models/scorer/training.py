"""Training the scorer and the gate: AdamW, the two-phase schedule, the state of best
validation kept (:func:`train_scorer`, :func:`train_gate`), on any device, and in DDP under
``torchrun`` (every process its share of each epoch, ``batch_size`` per process)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from trajmem import torch_runtime as rt
from trajmem import training
from trajmem.errors import ConfigError
from trajmem.training import Stage, TrainRun

from .losses import failures, gate_loss, scorer_loss
from .models import FeasibilityGate, SceneScorer, ScorerConfig, SelectionContext

# -- training -----------------------------------------------------------------------------------
Rate = float | tuple[float, float]


@dataclass(frozen=True)
class SelectionTrainConfig:
    """The paper's scorer recipe by default: ``epochs`` (5 + 3) in two phases, batch 32,
    ``lr`` 1e-5 then 2e-6 (the ego adapter's ``ego_lr`` 1e-4 then 2e-5), AdamW with weight decay
    0.01, clipping 1.0. A rate is one number for both phases or ``(phase 1, phase 2)``.
    ``steps``: optimizer steps in all instead of epochs (small data; the phases keep their
    share). ``eval_every`` steps (default: every epoch); the state of best validation is kept.
    ``set_size`` ``(lo, hi)``: every step trains on a random subset of each set's candidates
    of a size drawn uniformly from ``lo..hi`` (GTRS's vocabulary dropout), so a model that
    attends across candidates learns sets of every size it will be used on; ``None`` (the
    paper's): the whole set."""

    epochs: tuple[int, int] = (5, 3)
    batch_size: int = 32
    lr: Rate = (1e-5, 2e-6)
    ego_lr: Rate = (1e-4, 2e-5)
    weight_decay: float = 0.01
    steps: int | None = None
    clip: float = 1.0
    eval_every: int | None = None
    seed: int = 42
    set_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        e = self.epochs
        if not (
            isinstance(e, tuple) and len(e) == 2 and all(isinstance(x, int) and x >= 0 for x in e) and sum(e)  # type: ignore[arg-type]
        ):
            raise ConfigError(f"epochs must be (phase 1, phase 2) non-negative integers, got {e!r}")
        for name in ("batch_size", "steps", "eval_every"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        z = self.set_size
        if z is not None and not (
            isinstance(z, tuple)
            and len(z) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) for x in z)
            and 1 <= z[0] <= z[1]
        ):
            raise ConfigError(f"set_size must be None or (lo, hi) integers with 1 <= lo <= hi, got {z!r}")

    def rates(self, phase: int) -> tuple[float, float]:
        """``(lr, ego_lr)`` of phase 0 or 1."""
        pick = [r if isinstance(r, (int, float)) else r[phase] for r in (self.lr, self.ego_lr)]
        return float(pick[0]), float(pick[1])


#: How :func:`train_gate` picks the state it keeps.
GATE_SELECT = ("tau", "log_loss")

#: The gate's recipe: AdamW lr 3e-4, weight decay 1e-3, the scorer's 8 epochs in one phase.
GATE_TRAIN = SelectionTrainConfig(epochs=(8, 0), lr=3e-4, ego_lr=3e-4, weight_decay=1e-3)


def two_phase(step: int, total: int, phase1_fraction: float) -> int:
    """The phase (0 or 1) of optimizer step ``step`` of ``total`` when phase 1 takes the first
    ``phase1_fraction`` of them."""
    return 0 if step < round(phase1_fraction * total) else 1


@dataclass
class SelectionData:
    """Candidate sets ``traj (B, K, 8, 3)``, labels ``(B, K)`` per field, context arrays, and
    ``prior (B, K)``: the candidates' retrieval cosines (needed by a scorer with
    ``ScorerConfig(prior=True)``); ``geometry (B, K, G)``: their geometric features (needed
    by a scorer with ``ScorerConfig(geometry=True)``, :mod:`.geometry`)."""

    traj: torch.Tensor
    labels: dict[str, torch.Tensor]
    speed: torch.Tensor
    command: torch.Tensor
    scene: torch.Tensor
    prior: torch.Tensor | None = None
    geometry: torch.Tensor | None = None

    def ctx(self, idx: Any, cand: Any = None) -> SelectionContext:
        geo = None if self.geometry is None else self.geometry[idx]
        if geo is not None and cand is not None:
            geo = geo[:, cand]
        return SelectionContext(
            speed=self.speed[idx], command=self.command[idx], scene=self.scene[idx], geometry=geo
        )

    def to(self, device: Any) -> SelectionData:
        """The same sets with every tensor on ``device``."""
        return SelectionData(
            traj=self.traj.to(device),
            labels={k: v.to(device) for k, v in self.labels.items()},
            speed=torch.as_tensor(self.speed).to(device),
            command=torch.as_tensor(self.command).to(device),
            scene=torch.as_tensor(self.scene).to(device),
            prior=None if self.prior is None else torch.as_tensor(self.prior).to(device),
            geometry=None if self.geometry is None else torch.as_tensor(self.geometry).to(device),
        )

    def batch(self, idx: torch.Tensor, cand: torch.Tensor | None = None) -> tuple[Any, ...]:
        """``(traj, ctx, prior, labels)`` of sets ``idx``, restricted to candidates ``cand``."""
        traj, labels = self.traj[idx], {k: v[idx] for k, v in self.labels.items()}
        prior = None if self.prior is None else self.prior[idx]
        if cand is not None:
            traj, labels = traj[:, cand], {k: v[:, cand] for k, v in labels.items()}
            prior = None if prior is None else prior[:, cand]
        return traj, self.ctx(idx, cand), prior, labels

    def __len__(self) -> int:
        return len(self.traj)


def candidate_subset(tc: SelectionTrainConfig, k: int, rng: np.random.Generator) -> torch.Tensor | None:
    """The candidates ``(m,)`` int64, sorted, one training step sees (``tc.set_size``), drawn
    from the step's ``rng``; ``None`` for all ``k``."""
    if tc.set_size is None:
        return None
    lo, hi = min(tc.set_size[0], k), min(tc.set_size[1], k)
    m = int(rng.integers(lo, hi + 1))
    return torch.as_tensor(np.sort(rng.permutation(k)[:m]), dtype=torch.int64)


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
    device: str = "cpu",
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
) -> tuple[SceneScorer, dict[str, Any]]:
    """Train the scorer on ``device``; the state of best validation selected PDMS is kept.
    ``run_dir``: a training state per epoch (and on Ctrl-C); ``resume=True`` continues from the
    newest exactly."""
    run = TrainRun.start(device, seed=tc.seed)
    dev = run.device
    model = SceneScorer(cfg).to(dev)
    ego = list(model.ego_adapter.parameters())
    ego_ids = {id(p) for p in ego}
    lr, ego_lr = tc.rates(0)
    opt = torch.optim.AdamW(
        [
            {"params": [p for p in model.parameters() if id(p) not in ego_ids], "lr": lr},
            {"params": ego, "lr": ego_lr},
        ],
        weight_decay=tc.weight_decay,
    )
    val_d, train_d = val.to(dev), train.to(dev)

    def evaluate() -> dict[str, float]:
        model.eval()
        with torch.no_grad():
            logits, _ = model(val_d.traj, val_d.ctx(slice(None)), val_d.prior)
        pdms = selected_pdms(torch.sigmoid(logits[..., -1]).cpu().numpy(), val_d.labels["pdms"].cpu().numpy())
        return {"val_selected_pdms": pdms}

    def loss(b: training.Batch) -> tuple[torch.Tensor, dict[str, float]]:
        idx = torch.as_tensor(b.rows, device=dev)
        cand = candidate_subset(tc, train_d.traj.shape[1], b.rng)
        traj, ctx, prior, labels = train_d.batch(idx, None if cand is None else cand.to(dev))
        logits, _ = b.net(traj, ctx, prior)
        return scorer_loss(logits, labels)[0], {}

    fit = training.fit(
        _selection_stage("train-scorer", model, opt, loss, evaluate, "val_selected_pdms", len(train), tc),
        run, run_dir=run_dir, resume=resume, progress=progress,
    )  # fmt: skip
    model.to("cpu")
    return model, {
        "val_selected_pdms": fit.best,
        "initial": fit.initial,
        "best_step": fit.best_step,
        "steps": fit.steps,
        "seconds": fit.seconds,
        "device": str(dev),
        **asdict(tc),
    }


def _selection_stage(
    name: str,
    module: nn.Module,
    opt: Any,
    loss: Any,
    evaluate: Any,
    metric: str,
    n_train: int,
    tc: SelectionTrainConfig,
) -> Stage:
    """What both selection models give the loop: epochs (or ``tc.steps``) in two phases whose
    rates ``tc.rates(phase)`` are set on the optimizer's groups in order, clipping, validation
    every epoch (or ``eval_every`` steps), the state of best validation kept."""
    world = rt.current_world()
    per_epoch = rt.steps_per_epoch(n_train, tc.batch_size, world)
    total = tc.steps if tc.steps is not None else sum(tc.epochs) * per_epoch
    frac = tc.epochs[0] / sum(tc.epochs)

    def set_rates(step: int) -> None:
        for g, rate in zip(opt.param_groups, tc.rates(two_phase(step, total, frac))):
            g["lr"] = rate

    return Stage(
        name=name, module=module, optimizer=opt, loss=loss, evaluate=evaluate, metric=metric, n_train=n_train,
        batch_size=tc.batch_size, steps=total, seed=tc.seed, clip=tc.clip, settings=asdict(tc),
        eval_every=tc.eval_every, set_rates=set_rates,
    )  # fmt: skip


def train_gate(
    scorer: SceneScorer,
    train: SelectionData,
    val: SelectionData,
    *,
    tau: float = 0.2,
    target: str = "dac",
    across_candidates: bool = True,
    pos_weight: float = 8.0,
    select: str = "tau",
    tc: SelectionTrainConfig = GATE_TRAIN,
    device: str = "cpu",
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
) -> tuple[FeasibilityGate, dict[str, Any]]:
    """Train the gate on ``device`` (AdamW lr 3e-4, weight decay 1e-3, clipping 1.0) to predict
    ``target`` failures (``"dac"``, the paper's; or ``"nc+dac"``); the state of best validation
    recall of failures at ``tau`` plus specificity (the share of feasible candidates kept; their
    sum is twice the balanced accuracy) is kept. (Recall plus the mean PDMS of the kept ones,
    the first measure, rewarded a gate that rejects nearly everything: on simulated scenes it
    then fell back to the top-1 retrieval at every scene time.) ``across_candidates``: see
    :class:`FeasibilityGate`.

    ``pos_weight``: the BCE weight of failures (the paper's 8 inflates the odds of failure about
    8-fold: the probabilities then do not mean what they say; 1 leaves them unbiased).
    ``select``: what picks the kept state — ``"tau"`` (the paper's: recall + specificity at
    ``tau``, right only for a gate deployed at that ``tau``) or ``"log_loss"`` (the unweighted
    validation BCE, a proper score that does not depend on a threshold: for a gate whose
    threshold is chosen later, on validation, after calibration)."""
    if select not in GATE_SELECT:
        raise ConfigError(f"select must be one of {GATE_SELECT}, got {select!r}")
    if isinstance(pos_weight, bool) or not isinstance(pos_weight, (int, float)) or not pos_weight > 0:
        raise ConfigError(f"pos_weight must be a positive number, got {pos_weight!r}")
    if not (isinstance(tau, (int, float)) and 0.0 <= tau <= 1.0):
        raise ConfigError(f"tau must be a probability in [0, 1], got {tau!r}")
    run = TrainRun.start(device, seed=tc.seed)
    dev = run.device
    scorer.to(dev)
    gate = FeasibilityGate(scorer, across_candidates=across_candidates).to(dev)
    params = [p for p in gate.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.rates(0)[0], weight_decay=tc.weight_decay)
    val_d, train_d = val.to(dev), train.to(dev)
    fv = failures(val_d.labels, target).cpu().numpy()
    metric = "val_recall_plus_specificity" if select == "tau" else "val_neg_log_loss"

    def evaluate() -> dict[str, float]:
        gate.eval()
        with torch.no_grad():
            logits = gate(val_d.traj, val_d.ctx(slice(None)), val_d.prior)
            if select == "log_loss":
                target_v = torch.as_tensor(fv, dtype=logits.dtype, device=logits.device)
                bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target_v)
                return {metric: -float(bce)}
            p = torch.sigmoid(logits).cpu().numpy()
        rejected = p > tau
        recall = (rejected & (fv > 0)).sum() / max(1, (fv > 0).sum())
        specificity = (~rejected & (fv == 0)).sum() / max(1, (fv == 0).sum())
        return {metric: float(recall + specificity)}

    def loss(b: training.Batch) -> tuple[torch.Tensor, dict[str, float]]:
        idx = torch.as_tensor(b.rows, device=dev)
        cand = candidate_subset(tc, train_d.traj.shape[1], b.rng)
        traj, ctx, prior, labels = train_d.batch(idx, None if cand is None else cand.to(dev))
        value = gate_loss(b.net(traj, ctx, prior), failures(labels, target), pos_weight=float(pos_weight))[0]
        return value, {}

    fit = training.fit(_selection_stage("train-gate", gate, opt, loss, evaluate, metric, len(train), tc), run,
                       run_dir=run_dir, resume=resume, progress=progress)  # fmt: skip
    gate.to("cpu")
    scorer.to("cpu")
    return gate, {
        metric: fit.best,
        "pos_weight": float(pos_weight),
        "select": select,
        "best_step": fit.best_step,
        "steps": fit.steps,
        "seconds": fit.seconds,
        "target": target,
        "across_candidates": bool(across_candidates),
        "device": str(dev),
    }
