"""Training of the Stage-1 trajectory autoencoder (torch).

AdamW (lr 2e-4, weight decay 0.05), batch 256, gradient clipping 1.0, bf16 autocast where the
device supports it, up to 40 epochs with a cosine learning-rate decay after a one-epoch
warm-up, the weights of the lowest validation ADE kept, seed 42 for Python, numpy and torch.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._progress import bar_disable
from ..errors import ConfigError
from ..trajectory import as_trajectories
from .transformer import TrajectoryEncoder, TrajectoryEncoderConfig, _torch, reconstruction_loss


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 40
    batch_size: int = 256
    lr: float = 2e-4
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    seed: int = 42
    amp: str = "auto"  # "auto": bf16 where supported; "bf16"; "off"
    schedule: str = "cosine"  # "cosine" (one warm-up epoch) or "constant"
    max_steps: int | None = None  # stop early (a brief run of a large model)
    max_seconds: float | None = None

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.grad_clip > 0):
            raise ConfigError(f"lr, weight_decay and grad_clip must be positive, got {self}")
        if self.amp not in ("auto", "bf16", "off"):
            raise ConfigError(f"amp must be 'auto', 'bf16' or 'off', got {self.amp!r}")
        if self.schedule not in ("cosine", "constant"):
            raise ConfigError(f"schedule must be 'cosine' or 'constant', got {self.schedule!r}")


@dataclass
class TrainResult:
    encoder: TrajectoryEncoder
    history: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = -1
    best_val_ade: float = float("inf")
    untrained_val_ade: float = float("inf")
    seconds: float = 0.0
    steps: int = 0
    amp: str = "off"
    checkpoint: str | None = None

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("encoder")
        d["fingerprint"] = self.encoder.fingerprint
        return d


def bf16_supported(device: str) -> bool:
    """Whether ``device`` trains in bf16 natively (:func:`trajmem.torch_runtime.bf16_supported`)."""
    from ..torch_runtime import bf16_supported as supported

    return supported(device)


def seed_everything(seed: int) -> None:
    from ..torch_runtime import seed_everything as seed_all

    seed_all(seed)


def ade_fde(pred: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-trajectory ADE and FDE (m) of ``(N, T, 2)`` arrays."""
    d = np.linalg.norm(pred[..., :2] - target[..., :2], axis=-1)
    return d.mean(-1), d[:, -1]


def evaluate(encoder: TrajectoryEncoder, trajectories: np.ndarray) -> dict[str, float]:
    """Reconstruction ADE/FDE (m) in eval mode, float32."""
    traj = as_trajectories(trajectories, horizon=encoder.cfg.horizon)
    rec = encoder.reconstruct(traj)
    ade, fde = ade_fde(rec, traj[..., :2])
    return {"ade": float(ade.mean()), "fde": float(fde.mean())}


def train_autoencoder(
    train: object,
    val: object,
    *,
    config: TrajectoryEncoderConfig | None = None,
    train_config: TrainConfig | None = None,
    encoder: TrajectoryEncoder | None = None,
    device: str = "cpu",
    checkpoint_dir: str | Path | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    on_epoch_end: Callable[[dict[str, float]], None] | None = None,
    progress: bool = True,
    resume_with_changes: bool = False,
) -> TrainResult:
    """Train encoder + decoder to reconstruct ``train`` ``(N, 8, 3|2)``; keep the weights of
    the lowest ADE on ``val`` (held-out logs). Saves them to ``checkpoint_dir`` if given.

    ``device``: ``"cpu"``, ``"cuda[:n]"`` or ``"auto"``; bf16 autocast where it supports it
    (``TrainConfig.amp``), recorded in the checkpoint. Under ``torchrun`` every process trains
    on its share of each epoch (a ``DistributedSampler``; ``batch_size`` per process) in DDP,
    NCCL on CUDA, gloo on the CPU; rank 0 evaluates, logs and saves. ``run_dir`` (default
    ``checkpoint_dir/train-state``) receives a training state after every epoch (model,
    optimizer, step, best weights, RNG states); ``resume=True`` continues from the newest one
    there, exactly as the uninterrupted run would have (a state saved with other training
    settings is refused naming them, unless ``resume_with_changes``; one of another model width
    is a :class:`CheckpointError` naming both shapes). ``on_epoch_end(record)`` is called on
    every process after each epoch with its history record.
    """
    torch = _torch()
    from tqdm.auto import tqdm

    from .. import torch_runtime as rt

    tc = train_config or TrainConfig()
    dev = rt.resolve_device(device)
    world = rt.init_distributed(dev)
    rt.seed_everything(tc.seed)
    enc = encoder or TrajectoryEncoder(config or TrajectoryEncoderConfig(), seed=tc.seed, device=str(dev))
    enc.to(dev)
    cfg = enc.cfg
    tr = as_trajectories(train, "train", horizon=cfg.horizon)
    va = as_trajectories(val, "val", horizon=cfg.horizon)
    xy_tr = torch.from_numpy(np.ascontiguousarray(tr[..., : len(cfg.channels)]))
    precision = rt.precision_for(dev, tc.amp)
    params = list(enc.encoder.parameters()) + list(enc.decoder.parameters())
    net = rt.wrap_ddp(torch.nn.Sequential(enc.encoder, enc.decoder), dev)  # what DDP wraps
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    per_epoch = rt.steps_per_epoch(len(tr), tc.batch_size, world)
    total = tc.epochs * per_epoch if tc.max_steps is None else min(tc.max_steps, tc.epochs * per_epoch)
    warm = per_epoch

    def lr_at(step: int) -> float:
        if tc.schedule == "constant":
            return tc.lr
        if step < warm:
            return tc.lr * (step + 1) / warm
        frac = (step - warm) / max(1, total - warm)
        return tc.lr * 0.5 * (1 + np.cos(np.pi * min(frac, 1.0)))

    result = TrainResult(encoder=enc, amp="bf16" if precision == "bf16" else "off")
    result.untrained_val_ade = evaluate(enc, va)["ade"]
    best_state = None
    step, first_epoch, skip, partial = 0, 0, 0, (0.0, 0)
    states = Path(run_dir) if run_dir is not None else None
    if states is None and checkpoint_dir is not None:
        states = Path(checkpoint_dir) / "train-state"
    if resume:
        st, first_epoch, skip = rt.resume_point(
            states, device=dev, train_config=asdict(tc), allow_changes=resume_with_changes
        )
        rt.load_module_state(enc.encoder, st["encoder"], "the saved encoder")
        rt.load_module_state(enc.decoder, st["decoder"], "the saved decoder")
        opt.load_state_dict(st["optimizer"])
        step = int(st["step"])
        if skip:  # the loss so far of the epoch it continues
            partial = (st["running"], int(st["seen"]))
        best_state = st["best"]
        result.history = list(st["history"])
        result.best_epoch, result.best_val_ade = int(st["best_epoch"]), float(st["best_val_ade"])
        result.untrained_val_ade = float(st["untrained_val_ade"])
    t0 = time.perf_counter()
    bar = tqdm(
        total=total,
        initial=step,
        desc="train-encoder",
        unit="step",
        disable=bar_disable(progress and world.main),
    )
    stop = step >= total
    pace = rt.Pace("train-encoder", total, done=step, epochs=tc.epochs - first_epoch, states=states,
                   enabled=progress and world.main)  # fmt: skip

    def state(epoch: int) -> dict[str, Any]:
        return {
            "encoder": enc.encoder.state_dict(),
            "decoder": enc.decoder.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "epoch": epoch,
            "best": best_state,
            "best_epoch": result.best_epoch,
            "best_val_ade": result.best_val_ade,
            "untrained_val_ade": result.untrained_val_ade,
            "history": result.history,
            "train_config": asdict(tc),
            "precision": precision,
        }

    ctl = rt.DeferredInterrupt(states is not None and world.size == 1).install()
    try:
        for epoch in range(first_epoch, tc.epochs):
            if stop:
                break
            enc.encoder.train()
            enc.decoder.train()
            running, seen = partial if epoch == first_epoch else (0.0, 0)
            batches = rt.epoch_batches(len(tr), tc.batch_size, epoch=epoch, seed=tc.seed, world=world)
            for b, rows in enumerate(batches):
                if epoch == first_epoch and b < skip:
                    continue  # done before the interruption this run resumes from
                x = xy_tr[torch.from_numpy(rows)].to(dev)
                for g in opt.param_groups:
                    g["lr"] = lr_at(step)
                with rt.autocast(dev, precision):
                    pred = net(x)
                loss, _ = reconstruction_loss(pred.float(), x)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
                opt.step()
                step += 1
                running += float(loss.detach()) * len(x)
                seen += len(x)
                bar.update(1)
                pace.step()
                bar.set_postfix(loss=f"{running / seen:.4f}", best_val_ade=f"{result.best_val_ade:.4f}")
                if ctl.requested and states is not None:  # Ctrl-C: keep where we are, then stop
                    where = {"batch": b + 1, "running": running, "seen": seen}
                    rt.save_state(states / rt.interrupted_name(epoch), {**state(epoch), **where})
                    raise KeyboardInterrupt
                if step >= total or (
                    tc.max_seconds is not None and time.perf_counter() - t0 > tc.max_seconds
                ):
                    stop = True
                    break
            enc.invalidate_fingerprint()
            ev = evaluate(enc, va)
            record = {
                "epoch": epoch,
                "steps": step,
                "train_loss": rt.all_reduce_mean(running / max(seen, 1), dev),
                "val_ade": ev["ade"],
                "val_fde": ev["fde"],
                "seconds": time.perf_counter() - t0,
            }
            result.history.append(record)
            if ev["ade"] < result.best_val_ade:
                result.best_val_ade, result.best_epoch = ev["ade"], epoch
                best_state = {
                    "encoder": {k: v.detach().clone() for k, v in enc.encoder.state_dict().items()},
                    "decoder": {k: v.detach().clone() for k, v in enc.decoder.state_dict().items()},
                }
            if states is not None and world.main:
                rt.save_state(states / f"epoch-{epoch:04d}", state(epoch))
                rt.drop_interrupted(states)
            if on_epoch_end is not None:
                on_epoch_end(record)
    except KeyboardInterrupt:
        pace.interrupted(step)
        raise
    finally:
        ctl.restore()
    bar.close()
    if best_state is not None:
        enc.encoder.load_state_dict(best_state["encoder"])
        enc.decoder.load_state_dict(best_state["decoder"])
    enc.invalidate_fingerprint()
    result.seconds = time.perf_counter() - t0
    result.steps = step
    if checkpoint_dir is not None and world.main:
        enc.save(
            checkpoint_dir,
            extra={
                "training": {
                    **result.summary(),
                    "train_config": asdict(tc),
                    "precision": precision,
                    "device": str(dev),
                    "world_size": world.size,
                    "n_train": len(tr),
                    "n_val": len(va),
                }
            },
        )
        result.checkpoint = enc.checkpoint
    return result
