"""Training the scorer and the gate: AdamW, the two-phase schedule, the state of best
validation kept (:func:`train_scorer`, :func:`train_gate`), on any device, and in DDP under
``torchrun`` (every process its share of each epoch, ``batch_size`` per process)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from trajmem import torch_runtime as rt
from trajmem.errors import ConfigError
from trajmem.util import bar_disable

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
    ``ScorerConfig(prior=True)``)."""

    traj: torch.Tensor
    labels: dict[str, torch.Tensor]
    speed: torch.Tensor
    command: torch.Tensor
    scene: torch.Tensor
    prior: torch.Tensor | None = None

    def ctx(self, idx: Any) -> SelectionContext:
        return SelectionContext(speed=self.speed[idx], command=self.command[idx], scene=self.scene[idx])

    def to(self, device: Any) -> SelectionData:
        """The same sets with every tensor on ``device``."""
        return SelectionData(
            traj=self.traj.to(device),
            labels={k: v.to(device) for k, v in self.labels.items()},
            speed=torch.as_tensor(self.speed).to(device),
            command=torch.as_tensor(self.command).to(device),
            scene=torch.as_tensor(self.scene).to(device),
            prior=None if self.prior is None else torch.as_tensor(self.prior).to(device),
        )

    def batch(self, idx: torch.Tensor, cand: torch.Tensor | None = None) -> tuple[Any, ...]:
        """``(traj, ctx, prior, labels)`` of sets ``idx``, restricted to candidates ``cand``."""
        traj, labels = self.traj[idx], {k: v[idx] for k, v in self.labels.items()}
        prior = None if self.prior is None else self.prior[idx]
        if cand is not None:
            traj, labels = traj[:, cand], {k: v[:, cand] for k, v in labels.items()}
            prior = None if prior is None else prior[:, cand]
        return traj, self.ctx(idx), prior, labels

    def __len__(self) -> int:
        return len(self.traj)


def candidate_subset(tc: SelectionTrainConfig, k: int, gen: torch.Generator) -> torch.Tensor | None:
    """The candidates one training step sees (``tc.set_size``), or ``None`` for all ``k``."""
    if tc.set_size is None:
        return None
    lo, hi = min(tc.set_size[0], k), min(tc.set_size[1], k)
    m = int(torch.randint(lo, hi + 1, (1,), generator=gen))
    return torch.randperm(k, generator=gen)[:m].sort().values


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
    torch.manual_seed(tc.seed)
    dev = rt.resolve_device(device)
    rt.init_distributed(dev)
    model = SceneScorer(cfg).to(dev)
    net = rt.wrap_ddp(model, dev)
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

    def evaluate() -> float:
        model.eval()
        with torch.no_grad():
            logits, _ = model(val_d.traj, val_d.ctx(slice(None)), val_d.prior)
        return selected_pdms(torch.sigmoid(logits[..., -1]).cpu().numpy(), val_d.labels["pdms"].cpu().numpy())

    gen = torch.Generator().manual_seed(tc.seed)

    def batch_loss(idx: torch.Tensor) -> torch.Tensor:
        cand = candidate_subset(tc, train_d.traj.shape[1], gen)
        traj, ctx, prior, labels = train_d.batch(idx, None if cand is None else cand.to(idx.device))
        logits, _ = net(traj, ctx, prior)
        return scorer_loss(logits, labels)[0]

    def schedule(phase: int) -> None:
        for g, rate in zip(opt.param_groups, tc.rates(phase)):
            g["lr"] = rate

    fit = _fit(model, list(model.parameters()), opt, batch_loss, evaluate, len(train), tc, "train-scorer",
               progress, schedule, dev, None if run_dir is None else Path(run_dir), resume)  # fmt: skip
    model.to("cpu")
    return model, {
        "val_selected_pdms": fit["best"],
        "initial": fit["initial"],
        "best_step": fit["best_step"],
        "steps": fit["steps"],
        "seconds": fit["seconds"],
        "device": str(dev),
        **asdict(tc),
    }


def _fit(
    module: nn.Module,
    params: list,
    opt: Any,
    batch_loss: Any,
    evaluate: Any,
    n_train: int,
    tc: SelectionTrainConfig,
    desc: str,
    progress: bool,
    schedule: Any,
    device: Any,
    run_dir: Path | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """The loop both selection models share: epochs of seeded batches in two phases (or
    ``tc.steps`` in all), clipping, validation every epoch (or ``eval_every`` steps), and the
    state of best validation restored at the end. With ``run_dir`` a training state after every
    epoch (and, on a first Ctrl-C, of the step reached); ``resume`` continues from the newest
    one exactly."""
    world = rt.current_world()  # under torchrun: every process its share of each epoch
    per_epoch = rt.steps_per_epoch(n_train, tc.batch_size, world)
    n_epochs = sum(tc.epochs)
    total = tc.steps if tc.steps is not None else n_epochs * per_epoch
    frac = tc.epochs[0] / n_epochs
    eval_every = tc.eval_every or per_epoch
    step, epoch, skip = 0, 0, 0
    if resume:
        st, epoch, skip = rt.resume_point(run_dir, device=device, train_config=asdict(tc))
        rt.load_module_state(module, st["model"], f"the saved {desc} model")
        opt.load_state_dict(st["optimizer"])
        step = int(st["step"])
        best, init = float(st["best"]), float(st["initial"])
        best_step, best_state = int(st["best_step"]), st["best_state"]
    else:
        best = init = evaluate()
        best_state, best_step = {k: v.clone() for k, v in module.state_dict().items()}, 0

    def state(at_epoch: int) -> dict[str, Any]:
        return {"model": module.state_dict(), "optimizer": opt.state_dict(), "step": step, "epoch": at_epoch,
                "best": best, "initial": init, "best_step": best_step, "best_state": best_state,
                "train_config": asdict(tc)}  # fmt: skip

    t0 = time.perf_counter()
    bar = tqdm(total=total, initial=step, desc=desc, disable=bar_disable(progress and world.main))
    pace = rt.Pace(desc, total, done=step, states=run_dir, enabled=progress and world.main)
    ctl = rt.DeferredInterrupt(run_dir is not None and world.size == 1).install()
    try:
        while step < total:
            batches = rt.epoch_batches(n_train, tc.batch_size, epoch=epoch, seed=tc.seed, world=world)
            for b, rows in enumerate(batches):
                if b < skip:
                    continue  # done before the interruption this run resumes from
                schedule(two_phase(step, total, frac))
                module.train()
                loss = batch_loss(torch.as_tensor(rows, device=device))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, tc.clip)
                opt.step()
                step += 1
                bar.update(1)
                pace.step()
                if step % eval_every == 0 or step == total:
                    v = evaluate()
                    if v > best:
                        best, best_step = v, step
                        best_state = {k: t.clone() for k, t in module.state_dict().items()}
                if ctl.requested and run_dir is not None:  # Ctrl-C: keep where we are, then stop
                    rt.save_state(run_dir / rt.interrupted_name(epoch), {**state(epoch), "batch": b + 1})
                    raise KeyboardInterrupt
                if step >= total:
                    break
            skip = 0
            if run_dir is not None and world.main:
                rt.save_state(run_dir / f"epoch-{epoch:04d}", state(epoch))
                rt.drop_interrupted(run_dir)
            epoch += 1
    except KeyboardInterrupt:
        pace.interrupted(step)
        raise
    finally:
        ctl.restore()
    bar.close()
    module.load_state_dict(best_state)
    return {
        "best": best,
        "initial": init,
        "best_step": best_step,
        "steps": step,
        "seconds": time.perf_counter() - t0,
    }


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
    torch.manual_seed(tc.seed)
    dev = rt.resolve_device(device)
    rt.init_distributed(dev)
    scorer.to(dev)
    gate = FeasibilityGate(scorer, across_candidates=across_candidates).to(dev)
    net = rt.wrap_ddp(gate, dev)
    params = [p for p in gate.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.rates(0)[0], weight_decay=tc.weight_decay)
    val_d, train_d = val.to(dev), train.to(dev)
    fv = failures(val_d.labels, target).cpu().numpy()

    def evaluate() -> float:
        gate.eval()
        with torch.no_grad():
            logits = gate(val_d.traj, val_d.ctx(slice(None)), val_d.prior)
            if select == "log_loss":
                target_v = torch.as_tensor(fv, dtype=logits.dtype, device=logits.device)
                return -float(torch.nn.functional.binary_cross_entropy_with_logits(logits, target_v))
            p = torch.sigmoid(logits).cpu().numpy()
        rejected = p > tau
        recall = (rejected & (fv > 0)).sum() / max(1, (fv > 0).sum())
        specificity = (~rejected & (fv == 0)).sum() / max(1, (fv == 0).sum())
        return float(recall + specificity)

    gen = torch.Generator().manual_seed(tc.seed)

    def batch_loss(idx: torch.Tensor) -> torch.Tensor:
        cand = candidate_subset(tc, train_d.traj.shape[1], gen)
        traj, ctx, prior, labels = train_d.batch(idx, None if cand is None else cand.to(idx.device))
        return gate_loss(net(traj, ctx, prior), failures(labels, target), pos_weight=float(pos_weight))[0]

    def schedule(phase: int) -> None:
        for g in opt.param_groups:
            g["lr"] = tc.rates(phase)[0]

    fit = _fit(gate, params, opt, batch_loss, evaluate, len(train), tc, "train-gate", progress, schedule, dev,
               None if run_dir is None else Path(run_dir), resume)  # fmt: skip
    gate.to("cpu")
    scorer.to("cpu")
    return gate, {
        ("val_recall_plus_specificity" if select == "tau" else "val_neg_log_loss"): fit["best"],
        "pos_weight": float(pos_weight),
        "select": select,
        "best_step": fit["best_step"],
        "steps": fit["steps"],
        "seconds": fit["seconds"],
        "target": target,
        "across_candidates": bool(across_candidates),
        "device": str(dev),
    }
