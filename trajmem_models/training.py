"""Training the intent predictor against a frozen trajectory encoder, from cached scene tokens.

AdamW (lr 1e-5, weight decay 0.05), dropout 0.1 (in the model), bf16 autocast where the CPU or
GPU supports it, gradient clipping 1.0, seed 42 (Python, numpy, torch), a progress bar with the
running loss; each step draws, per sample, one of its cached views (clean or augmented, with
the paired history poses masked). The state of best validation cosine (clean views) is kept.
Under ``torchrun`` (DDP; gloo on the CPU) every process takes its share of each batch and the
InfoNCE targets are gathered across processes; process 0 keeps the result.
"""

from __future__ import annotations

import random
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from trajmem.errors import ConfigError, FingerprintMismatchError

from .feature_cache import FeatureCache
from .intent import IntentConfig, IntentPredictor
from .losses import intent_loss


@dataclass(frozen=True)
class IntentTrainConfig:
    lr: float = 1e-5
    weight_decay: float = 0.05
    batch_size: int = 32
    steps: int = 1000
    clip: float = 1.0
    amp: str = "auto"  # "auto" | "bf16" | "off"
    eval_every: int = 50
    seed: int = 42

    def __post_init__(self) -> None:
        if self.amp not in ("auto", "bf16", "off"):
            raise ConfigError(f"amp must be 'auto', 'bf16' or 'off', got {self.amp!r}")
        for name in ("batch_size", "steps", "eval_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")


@dataclass
class IntentSamples:
    """Samples: ``ids`` (their feature-cache keys), ``history (N, 4, 3)``, ``command (N,)``,
    ``future (N, 8, 3)`` (the targets' trajectories)."""

    ids: list[str]
    history: np.ndarray
    command: np.ndarray
    future: np.ndarray


@dataclass
class IntentTrainResult:
    predictor: IntentPredictor
    steps: int
    seconds: float
    best_step: int
    best_val_cos: float
    initial_val_cos: float
    losses: list[dict[str, float]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k not in ("predictor", "losses")} | {
            "final_loss": self.losses[-1] if self.losses else None
        }


def _amp_enabled(mode: str) -> bool:
    if mode == "off":
        return False
    if mode == "bf16":
        return True
    return (
        torch.cuda.is_available()
        and torch.cuda.is_bf16_supported()
        or bool(
            getattr(torch.backends, "mkldnn", None)
            and torch.backends.mkldnn.is_available()
            and torch.cpu._is_avx512_bf16_supported()
        )
    )


def _world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@torch.no_grad()
def validation_cosine(
    pred: IntentPredictor,
    samples: IntentSamples,
    rows: np.ndarray,
    targets: torch.Tensor,
    cache: FeatureCache | None,
) -> float:
    """Mean token-wise cosine between predictions (clean views) and targets of ``rows``."""
    model = pred.model
    model.eval()
    scene = None
    if pred.config.use_images:
        scene, _ = cache.get(cache.rows([samples.ids[i] for i in rows]), np.zeros(len(rows), np.int64))
    out = model(torch.as_tensor(samples.history[rows]), torch.as_tensor(samples.command[rows]), scene)
    return float(torch.nn.functional.cosine_similarity(out, targets[rows], dim=-1).mean())


def train_intent(
    samples: IntentSamples,
    train_rows: np.ndarray,
    val_rows: np.ndarray,
    *,
    trajectory_encoder: Any,
    cache: FeatureCache | None = None,
    config: IntentConfig | None = None,
    train_config: IntentTrainConfig = IntentTrainConfig(),
    init: IntentPredictor | None = None,
    progress: bool = True,
) -> IntentTrainResult:
    """Train (or continue ``init``) and return the predictor of best validation cosine."""
    tc = train_config
    fp = trajectory_encoder.fingerprint
    if init is not None:
        init.check_space(fp)
    random.seed(tc.seed)
    np.random.seed(tc.seed)  # noqa: NPY002  (legacy global state some user code still reads)
    torch.manual_seed(tc.seed)
    rank, world = _world()
    targets = torch.as_tensor(trajectory_encoder.encode(samples.future))  # frozen encoder: fixed targets
    if config is None:
        config = init.config if init is not None else IntentConfig.small()
    if config.latent_dim != targets.shape[-1]:
        raise ConfigError(
            f"latent_dim {config.latent_dim} is not the trajectory encoder's {targets.shape[-1]}"
        )
    if config.use_images:
        if cache is None:
            raise ConfigError("a predictor that uses images needs a feature cache")
        if cache.tokens.shape[-1] != config.scene_dim:
            raise ConfigError(
                f"scene_dim {config.scene_dim} is not the cached tokens' {cache.tokens.shape[-1]}"
            )
    backbone = None if cache is None or not config.use_images else cache.backbone
    pred = init or IntentPredictor.new(
        config,
        trajectory_fingerprint=fp,
        seed=tc.seed,
        backbone=backbone,
        backbone_fingerprint=None if backbone is None else cache.backbone_fingerprint,
    )
    model = pred.model
    ddp = world > 1
    net = torch.nn.parallel.DistributedDataParallel(model) if ddp else model
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    amp = _amp_enabled(tc.amp)
    rng = np.random.default_rng(tc.seed)  # the same stream on every process
    train_rows = np.asarray(train_rows)
    init_cos = best_cos = validation_cosine(pred, samples, val_rows, targets, cache)
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    best_step, losses = 0, []
    t0 = time.perf_counter()
    bar = tqdm(range(1, tc.steps + 1), desc="train-intent", disable=not progress or rank != 0)
    for step in bar:
        model.train()
        batch = rng.choice(train_rows, size=min(tc.batch_size, len(train_rows)), replace=False)
        batch = np.array_split(batch, world)[rank]
        scene = keep = None
        if config.use_images:
            views = rng.integers(0, cache.n_views, size=len(batch))
            scene, keep = cache.get(cache.rows([samples.ids[i] for i in batch]), views)
        with torch.autocast(
            "cuda" if torch.cuda.is_available() else "cpu", dtype=torch.bfloat16, enabled=amp
        ):
            out = net(
                torch.as_tensor(samples.history[batch]), torch.as_tensor(samples.command[batch]), scene, keep
            )
        loss, parts = intent_loss(out.float(), targets[batch])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.clip)
        opt.step()
        losses.append(parts)
        if rank == 0:
            bar.set_postfix(loss=f"{parts['total']:.4f}", best_val_cos=f"{best_cos:.4f}")
        if step % tc.eval_every == 0 or step == tc.steps:
            cos = validation_cosine(pred, samples, val_rows, targets, cache)
            if cos > best_cos:
                best_cos, best_step = cos, step
                best_state = {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(best_state)
    pred.extra = {
        "training": {"best_step": best_step, "best_val_cos": best_cos, "steps": tc.steps, **asdict(tc)}
    }
    return IntentTrainResult(
        predictor=pred,
        steps=tc.steps,
        seconds=time.perf_counter() - t0,
        best_step=best_step,
        best_val_cos=best_cos,
        initial_val_cos=init_cos,
        losses=losses,
    )


__all__ = [
    "IntentSamples",
    "IntentTrainConfig",
    "IntentTrainResult",
    "train_intent",
    "FingerprintMismatchError",
]
