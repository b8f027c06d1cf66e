"""Training of the Stage-1 trajectory autoencoder (torch).

AdamW (lr 2e-4, weight decay 0.05), batch 256, gradient clipping 1.0, bf16 autocast where the
device supports it, up to 40 epochs with a cosine learning-rate decay after a one-epoch
warm-up, the weights of the lowest validation ADE kept, seed 42 for Python, numpy and torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import torch_runtime as rt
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
    from .. import training
    from ..training import Stage, TrainRun

    tc = train_config or TrainConfig()
    run = TrainRun.start(device, amp=tc.amp, seed=tc.seed)
    dev, world, precision = run.device, run.world, run.precision
    enc = encoder or TrajectoryEncoder(config or TrajectoryEncoderConfig(), seed=tc.seed, device=str(dev))
    enc.to(dev)
    cfg = enc.cfg
    tr = as_trajectories(train, "train", horizon=cfg.horizon)
    va = as_trajectories(val, "val", horizon=cfg.horizon)
    xy_tr = torch.from_numpy(np.ascontiguousarray(tr[..., : len(cfg.channels)]))
    model = torch.nn.Sequential(enc.encoder, enc.decoder)  # what the optimizer trains and DDP wraps
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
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

    def set_rates(step: int) -> None:
        for g in opt.param_groups:
            g["lr"] = lr_at(step)

    def loss(batch: training.Batch) -> tuple[Any, dict[str, float]]:
        x = xy_tr[torch.from_numpy(batch.rows)].to(dev)
        with batch.autocast():
            pred = batch.net(x)
        value, _ = reconstruction_loss(pred.float(), x)
        return value, {}

    def validate() -> dict[str, float]:
        enc.invalidate_fingerprint()
        ev = evaluate(enc, va)
        return {"val_ade": ev["ade"], "val_fde": ev["fde"]}

    states = Path(run_dir) if run_dir is not None else None
    if states is None and checkpoint_dir is not None:
        states = Path(checkpoint_dir) / "train-state"
    stage = Stage(
        name="train-encoder", module=model, optimizer=opt, loss=loss, evaluate=validate,
        metric="val_ade", higher_is_better=False, n_train=len(tr), batch_size=tc.batch_size,
        steps=total, seed=tc.seed, clip=tc.grad_clip, settings=asdict(tc), set_rates=set_rates,
        max_seconds=tc.max_seconds,
    )  # fmt: skip
    fit = training.fit(stage, run, run_dir=states, resume=resume, resume_with_changes=resume_with_changes,
                       progress=progress, on_epoch_end=on_epoch_end)  # fmt: skip
    enc.invalidate_fingerprint()
    result = TrainResult(
        encoder=enc,
        history=fit.history,
        best_epoch=fit.best_epoch,
        best_val_ade=fit.best,
        untrained_val_ade=fit.initial,
        seconds=fit.seconds,
        steps=fit.steps,
        amp="bf16" if precision == "bf16" else "off",
    )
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
