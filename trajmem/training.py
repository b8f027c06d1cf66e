"""The one training loop every stage runs through (torch extra).

A stage — the Stage-1 trajectory autoencoder, the intent predictor, the scorer, the gate —
supplies what is its own (:class:`Stage`: the module, its optimizer, the loss of one batch, a
validation that says which state is best, the learning-rate schedule); :func:`fit` does the
rest, the same way for each:

- **devices and processes** (:class:`TrainRun`): the device, the process group under
  ``torchrun`` (NCCL on CUDA, gloo on the CPU), the module in DDP, every process its share of
  each epoch through a ``DistributedSampler`` (:func:`trajmem.torch_runtime.epoch_batches`);
- **precision**: bf16 autocast where the device computes in it (``amp``), offered to the loss
  as :meth:`Batch.autocast`, so a stage keeps its loss itself in float32;
- **progress**: a tqdm bar and the run's plan and pace on stderr (rank 0);
- **checkpoints**: a training state after every epoch (safetensors + JSON, no pickle:
  :func:`trajmem.torch_runtime.save_state`) with the model, optimizer, counters, history, the
  best state so far and every RNG state; ``resume=True`` continues from the newest one exactly
  as the uninterrupted run would have gone on (settings that differ are refused by name);
- **the Ctrl-C checkpoint**: a first Ctrl-C is deferred to the end of the step, the state of
  that step is saved (``epoch-NNNN-interrupted``) and :class:`KeyboardInterrupt` raised; a
  resume continues inside the epoch;
- **what is kept**: the state of the best validation (the initial one competes) or the last.

Randomness a batch needs beyond torch's global generator (which augmented view, which subset
of candidates) comes from :attr:`Batch.rng`, seeded by ``(seed, epoch, rank, batch)``: a batch
draws the same whether or not the batches before it ran in this process, which is what an
exact resume inside an epoch needs. Why this loop and not Lightning's ``Trainer``:
``docs/design/training.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import torch_runtime as rt
from ._progress import bar_disable
from .errors import CheckpointError, ConfigError

#: what every training state of this loop holds
STATE_FIELDS = (
    "model", "optimizer", "step", "epoch", "best_state", "best", "initial", "best_step", "best_epoch",
    "history", "step_losses", "running", "seen", "stage", "train_config",
)  # fmt: skip


def _check_schema(st: dict[str, Any], name: str, where: Path | None) -> None:
    """A state this loop can continue: its fields, and written by the same stage."""
    missing = [k for k in STATE_FIELDS if k not in st]
    if missing:
        raise CheckpointError(
            f"the training state in {str(where)!r} was not written by this training loop (it lacks "
            f"{', '.join(missing)}; states of trajmem 0.1 do not resume): finish that run with the "
            "version that started it, or train again without resume"
        )
    if st["stage"] != name:
        raise CheckpointError(
            f"the training state in {str(where)!r} is one of {st['stage']!r}, not of {name!r}: "
            "resume each stage from its own run directory"
        )


@dataclass(frozen=True)
class TrainRun:
    """Where a training runs: ``device`` (a ``torch.device``), ``world`` (this process's rank of
    the ``torchrun`` group, or one process) and ``precision`` (``"bf16"`` or ``"float32"``).
    Build it with :meth:`start` before the models (it seeds every generator)."""

    device: Any
    world: rt.World
    precision: str

    @classmethod
    def start(cls, device: object = "cpu", *, amp: str = "off", seed: int = 42) -> TrainRun:
        """Resolve ``device`` (``"cpu"``, ``"cuda[:n]"``, ``"auto"``), join the process group
        ``torchrun`` describes, choose the precision for ``amp`` (``"auto"``, ``"bf16"``,
        ``"off"``) and seed Python, numpy and torch with ``seed``."""
        dev = rt.resolve_device(device)
        world = rt.init_distributed(dev)
        precision = rt.precision_for(dev, amp)
        rt.seed_everything(seed)
        return cls(device=dev, world=world, precision=precision)


@dataclass
class Batch:
    """One training step's batch: ``rows (B,)`` int64 row numbers of the training set, its
    ``epoch`` and ``index`` in the epoch, ``rng`` (seeded by seed, epoch, rank and index), and
    ``net``: the stage's module as this process trains it (in DDP under ``torchrun``)."""

    rows: np.ndarray
    epoch: int
    index: int
    rng: np.random.Generator
    net: Any
    run: TrainRun

    @property
    def device(self) -> Any:
        return self.run.device

    def autocast(self) -> AbstractContextManager[Any]:
        """The run's autocast context (bf16 where chosen; a no-op in float32)."""
        return rt.autocast(self.run.device, self.run.precision)


@dataclass
class Stage:
    """What one training stage gives :func:`fit`.

    ``name``: the progress label and the name in messages (``"train-encoder"``). ``module``:
    what the optimizer trains; its state is saved, restored and kept (best or last).
    ``optimizer``: over ``module``'s parameters. ``loss(batch) -> (loss, parts)``: the scalar
    loss of one :class:`Batch` and a dict of floats to log. ``evaluate() -> metrics``: the
    validation metrics (the stage sets eval mode itself); ``metric`` names the one that decides
    the best state, ``higher_is_better`` its direction. ``n_train``: rows of the training set.
    ``steps``: optimizer steps in all. ``eval_every``: steps between validations (``None``: at
    the end of every epoch). ``set_rates(step)``: the learning rates before ``step``.
    ``settings``: the training settings a resume must match (its config as a dict);
    ``resume_free``: those a resume may change. ``keep``: ``"best"`` or ``"last"``.
    ``record_steps``: keep every step's ``parts`` (in the result and the state). ``extra``:
    recorded in every state (beside the run's precision)."""

    name: str
    module: Any
    optimizer: Any
    loss: Callable[[Batch], tuple[Any, dict[str, float]]]
    evaluate: Callable[[], dict[str, float]]
    metric: str
    n_train: int
    batch_size: int
    steps: int
    seed: int
    clip: float
    settings: dict[str, Any]
    higher_is_better: bool = True
    eval_every: int | None = None
    set_rates: Callable[[int], None] | None = None
    keep: str = "best"
    max_seconds: float | None = None
    resume_free: tuple[str, ...] = rt.RESUME_FREE_SETTINGS
    record_steps: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.keep not in ("best", "last"):
            raise ConfigError(f"keep must be 'best' or 'last', got {self.keep!r}")
        for name in ("n_train", "batch_size", "steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{self.name}: {name} must be a positive integer, got {v!r}")
        if self.eval_every is not None and (isinstance(self.eval_every, bool) or self.eval_every < 1):
            raise ConfigError(f"{self.name}: eval_every must be a positive integer, got {self.eval_every!r}")


@dataclass
class FitResult:
    """What :func:`fit` did: ``steps`` taken (in all, a resumed run's included), wall-clock
    ``seconds`` of this call, the ``initial`` and ``best`` value of the stage's metric, the
    ``best_step``/``best_epoch`` it was reached at (0 / -1: the initial state), ``history`` (one
    record per validation: epoch, steps, mean train loss since the previous one, the metrics,
    seconds) and, with ``record_steps``, every step's loss parts."""

    steps: int
    seconds: float
    initial: float
    best: float
    best_step: int
    best_epoch: int
    history: list[dict[str, float]]
    step_losses: list[dict[str, float]]


def fit(
    stage: Stage,
    run: TrainRun,
    *,
    run_dir: str | Path | None = None,
    resume: bool = False,
    resume_with_changes: bool = False,
    progress: bool = True,
    on_epoch_end: Callable[[dict[str, float]], None] | None = None,
) -> FitResult:
    """Train ``stage`` on ``run``; see the module docstring. ``run_dir`` receives a training
    state after every epoch (rank 0) and on a first Ctrl-C; ``resume=True`` continues from the
    newest one there (a :class:`~trajmem.errors.ConfigError` where there is none; another
    width is a :class:`~trajmem.errors.CheckpointError` naming both shapes; other settings are
    refused by name unless ``resume_with_changes``). ``on_epoch_end(record)``: after every
    epoch's state is written, with the newest history record. On return ``stage.module`` holds
    the kept state (best or last)."""
    torch = rt._torch()
    from tqdm.auto import tqdm

    module, opt, world, dev = stage.module, stage.optimizer, run.world, run.device
    states = None if run_dir is None else Path(run_dir)
    net = rt.wrap_ddp(module, dev)
    params = [p for p in module.parameters() if p.requires_grad]
    per_epoch = rt.steps_per_epoch(stage.n_train, stage.batch_size, world)
    total = stage.steps
    epochs = -(-total // per_epoch)
    sign = 1.0 if stage.higher_is_better else -1.0

    def copy() -> dict[str, Any]:
        return {k: v.detach().clone() for k, v in module.state_dict().items()}

    step, first_epoch, skip, running, seen = 0, 0, 0, 0.0, 0
    history: list[dict[str, float]] = []
    step_losses: list[dict[str, float]] = []
    if resume:
        st, first_epoch, skip = rt.resume_point(
            states, device=dev, train_config=stage.settings, allow_changes=resume_with_changes,
            free=stage.resume_free,
        )  # fmt: skip
        _check_schema(st, stage.name, states)
        rt.load_module_state(module, st["model"], f"the saved {stage.name} model")
        opt.load_state_dict(st["optimizer"])
        step = int(st["step"])
        best_state, best, initial = st["best_state"], float(st["best"]), float(st["initial"])
        best_step, best_epoch = int(st["best_step"]), int(st["best_epoch"])
        history, step_losses = list(st["history"]), list(st["step_losses"])
        running, seen = float(st["running"]), int(st["seen"])  # the loss since the last validation
    else:
        initial = best = float(stage.evaluate()[stage.metric])
        best_state, best_step, best_epoch = copy(), 0, -1

    def state(epoch: int) -> dict[str, Any]:
        return {
            "model": module.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "epoch": epoch,
            "best_state": best_state,
            "best": best,
            "initial": initial,
            "best_step": best_step,
            "best_epoch": best_epoch,
            "history": history,
            "step_losses": step_losses,
            "running": running,
            "seen": seen,
            "stage": stage.name,
            "precision": run.precision,
            "train_config": stage.settings,
            **stage.extra,
        }

    def validate(epoch: int) -> None:
        nonlocal best, best_state, best_step, best_epoch, running, seen
        metrics = stage.evaluate()
        record = {
            "epoch": epoch,
            "steps": step,
            "train_loss": rt.all_reduce_mean(running / max(seen, 1), dev),
            **{k: float(v) for k, v in metrics.items()},
            "seconds": time.perf_counter() - t0,
        }
        history.append(record)
        value = float(metrics[stage.metric])
        if sign * value > sign * best:
            best, best_state, best_step, best_epoch = value, copy(), step, epoch
        running, seen = 0.0, 0

    t0 = time.perf_counter()
    show = progress and world.main
    bar = tqdm(total=total, initial=step, desc=stage.name, unit="step", disable=bar_disable(show))
    pace = rt.Pace(stage.name, total, done=step, epochs=epochs - first_epoch, states=states, enabled=show)
    ctl = rt.DeferredInterrupt(states is not None and world.size == 1).install()
    stop = step >= total
    try:
        for epoch in range(first_epoch, epochs):
            if stop:
                break
            batches = rt.epoch_batches(
                stage.n_train, stage.batch_size, epoch=epoch, seed=stage.seed, world=world
            )
            for b, rows in enumerate(batches):
                if epoch == first_epoch and b < skip:
                    continue  # done before the interruption this run resumes from
                if stage.set_rates is not None:
                    stage.set_rates(step)
                module.train()
                rng = np.random.default_rng([stage.seed, epoch, world.rank, b])
                loss, parts = stage.loss(Batch(rows, epoch, b, rng, net, run))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, stage.clip)
                opt.step()
                step += 1
                value = float(loss.detach())
                if not math.isfinite(value):
                    raise ConfigError(
                        f"{stage.name}: the loss is {value} at step {step} (epoch {epoch}); lower the "
                        "learning rate or check the inputs for non-finite values"
                    )
                running += value * len(rows)
                seen += len(rows)
                if stage.record_steps:
                    step_losses.append({k: float(v) for k, v in parts.items()})
                bar.update(1)
                pace.step()
                bar.set_postfix(loss=f"{value:.4f}", best=f"{best:.4f}")
                if stage.eval_every is not None and (step % stage.eval_every == 0 or step == total):
                    validate(epoch)
                if ctl.requested and states is not None:  # Ctrl-C: keep where we are, then stop
                    rt.save_state(states / rt.interrupted_name(epoch), {**state(epoch), "batch": b + 1})
                    raise KeyboardInterrupt
                if step >= total or (
                    stage.max_seconds is not None and time.perf_counter() - t0 > stage.max_seconds
                ):
                    stop = True
                    break
            if stage.eval_every is None:
                validate(epoch)
            if states is not None and world.main:
                rt.save_state(states / f"epoch-{epoch:04d}", state(epoch))
                rt.drop_interrupted(states)
            if on_epoch_end is not None and history:
                on_epoch_end(history[-1])
    except KeyboardInterrupt:
        pace.interrupted(step)
        raise
    finally:
        ctl.restore()
    bar.close()
    if stage.keep == "best":
        module.load_state_dict(best_state)
    return FitResult(
        steps=step,
        seconds=time.perf_counter() - t0,
        initial=initial,
        best=best,
        best_step=best_step,
        best_epoch=best_epoch,
        history=history,
        step_losses=step_losses,
    )


__all__ = ["Batch", "FitResult", "Stage", "TrainRun", "fit"]
