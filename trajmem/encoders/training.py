"""Training of the Stage-1 trajectory autoencoder (torch).

AdamW (lr 2e-4, weight decay 0.05), batch 256, gradient clipping 1.0, bf16 autocast where the
device supports it, up to 40 epochs with a cosine learning-rate decay after a one-epoch
warm-up, the weights of the lowest validation ADE kept, seed 42 for Python, numpy and torch.
"""

from __future__ import annotations

import copy
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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
    torch = _torch()
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if dev.type == "cpu":
        try:
            return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
        except AttributeError:  # pragma: no cover
            return False
    return False


def seed_everything(seed: int) -> None:
    torch = _torch()
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - seeds code that still uses the legacy global RNG
    torch.manual_seed(seed)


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
    progress: bool = True,
) -> TrainResult:
    """Train encoder + decoder to reconstruct ``train`` ``(N, 8, 3|2)``; keep the weights of
    the lowest ADE on ``val`` (held-out logs). Saves them to ``checkpoint_dir`` if given."""
    torch = _torch()
    from tqdm.auto import tqdm

    tc = train_config or TrainConfig()
    seed_everything(tc.seed)
    enc = encoder or TrajectoryEncoder(config or TrajectoryEncoderConfig(), seed=tc.seed, device=device)
    cfg = enc.cfg
    tr = as_trajectories(train, "train", horizon=cfg.horizon)
    va = as_trajectories(val, "val", horizon=cfg.horizon)
    xy_tr = torch.from_numpy(np.ascontiguousarray(tr[..., : len(cfg.channels)]))
    use_bf16 = tc.amp == "bf16" or (tc.amp == "auto" and bf16_supported(enc.device))
    params = list(enc.encoder.parameters()) + list(enc.decoder.parameters())
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    steps_per_epoch = max(1, -(-len(tr) // tc.batch_size))
    total = (
        tc.epochs * steps_per_epoch
        if tc.max_steps is None
        else min(tc.max_steps, tc.epochs * steps_per_epoch)
    )
    warm = steps_per_epoch

    def lr_at(step: int) -> float:
        if tc.schedule == "constant":
            return tc.lr
        if step < warm:
            return tc.lr * (step + 1) / warm
        frac = (step - warm) / max(1, total - warm)
        return tc.lr * 0.5 * (1 + np.cos(np.pi * min(frac, 1.0)))

    result = TrainResult(encoder=enc, amp="bf16" if use_bf16 else "off")
    result.untrained_val_ade = evaluate(enc, va)["ade"]
    best_state = None
    rng = np.random.default_rng(tc.seed)
    t0 = time.perf_counter()
    step = 0
    bar = tqdm(total=total, desc="train-encoder", unit="step", disable=not progress, leave=False)
    stop = False
    for epoch in range(tc.epochs):
        enc.encoder.train()
        enc.decoder.train()
        order = torch.from_numpy(rng.permutation(len(tr)))
        running, seen = 0.0, 0
        for s in range(0, len(tr), tc.batch_size):
            x = xy_tr[order[s : s + tc.batch_size]].to(enc.device)
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            with torch.autocast(
                device_type=torch.device(enc.device).type, dtype=torch.bfloat16, enabled=use_bf16
            ):
                pred = enc.decoder(enc.encoder(x))
            loss, _ = reconstruction_loss(pred.float(), x)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
            opt.step()
            step += 1
            running += float(loss.detach()) * len(x)
            seen += len(x)
            bar.update(1)
            bar.set_postfix(loss=f"{running / seen:.4f}", best_val_ade=f"{result.best_val_ade:.4f}")
            if step >= total or (tc.max_seconds is not None and time.perf_counter() - t0 > tc.max_seconds):
                stop = True
                break
        enc.invalidate_fingerprint()
        ev = evaluate(enc, va)
        result.history.append(
            {
                "epoch": epoch,
                "steps": step,
                "train_loss": running / max(seen, 1),
                "val_ade": ev["ade"],
                "val_fde": ev["fde"],
                "seconds": time.perf_counter() - t0,
            }
        )
        if ev["ade"] < result.best_val_ade:
            result.best_val_ade, result.best_epoch = ev["ade"], epoch
            best_state = (copy.deepcopy(enc.encoder.state_dict()), copy.deepcopy(enc.decoder.state_dict()))
        if stop:
            break
    bar.close()
    if best_state is not None:
        enc.encoder.load_state_dict(best_state[0])
        enc.decoder.load_state_dict(best_state[1])
    enc.invalidate_fingerprint()
    result.seconds = time.perf_counter() - t0
    result.steps = step
    if checkpoint_dir is not None:
        enc.save(
            checkpoint_dir,
            extra={
                "training": {
                    **result.summary(),
                    "train_config": asdict(tc),
                    "n_train": len(tr),
                    "n_val": len(va),
                }
            },
        )
        result.checkpoint = enc.checkpoint
    return result
