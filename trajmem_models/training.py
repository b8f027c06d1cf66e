"""Training the intent predictor (Stage 2) against a frozen trajectory encoder, from cached
scene tokens.

The paper's recipe by default: AdamW (lr 1e-5, weight decay 0.05), 8 samples per GPU, 10
epochs, the last epoch's weights (``keep="best"``: the best validation cosine instead), dropout
0.1 (in the model), gradient clipping 1.0, bf16 autocast where the device supports it, seed 42.
Each step draws, per sample, one of its cached views (clean or augmented, with the paired
history poses masked), from the batch's generator (seeded by seed, epoch, rank and batch).
Training runs through the one loop, :func:`trajmem.training.fit`: under ``torchrun`` every
process trains on its share of each epoch (a ``DistributedSampler``) in DDP — NCCL on CUDA,
gloo on the CPU — and the InfoNCE targets are gathered across processes; rank 0 logs, shows
progress and writes the training state after every epoch (``run_dir``; ``resume=True``
continues exactly).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajmem import torch_runtime as rt
from trajmem import training
from trajmem.errors import ConfigError, FingerprintMismatchError
from trajmem.training import Stage, TrainRun

from .feature_cache import FeatureCache
from .intent import IntentConfig, IntentPredictor
from .losses import intent_loss


@dataclass(frozen=True)
class IntentTrainConfig:
    """``batch_size`` per process; ``epochs`` over the training rows, or ``steps`` optimizer
    steps in all where given (small data); ``eval_every`` steps (default: every epoch);
    ``keep``: ``"last"`` (the paper's epoch-10 checkpoint) or ``"best"`` validation cosine."""

    lr: float = 1e-5
    weight_decay: float = 0.05
    batch_size: int = 8
    epochs: int = 10
    steps: int | None = None
    clip: float = 1.0
    amp: str = "auto"  # "auto" | "bf16" | "off"
    eval_every: int | None = None
    keep: str = "last"
    seed: int = 42

    def __post_init__(self) -> None:
        if self.amp not in ("auto", "bf16", "off"):
            raise ConfigError(f"amp must be 'auto', 'bf16' or 'off', got {self.amp!r}")
        if self.keep not in ("last", "best"):
            raise ConfigError(f"keep must be 'last' or 'best', got {self.keep!r}")
        for name in ("batch_size", "epochs", "steps", "eval_every"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")


@dataclass
class IntentSamples:
    """Samples: ``ids`` (their feature-cache keys), ``history (N, 4, 3)``, ``command (N,)``,
    ``future (N, 8, 3)`` (the targets' trajectories)."""

    ids: list[str]
    history: np.ndarray
    command: np.ndarray
    future: np.ndarray


@dataclass
class VectorScenes:
    """Scene tokens from a vector scene encoder trained with the predictor, end to end:
    ``encoder`` (a :class:`~trajmem_models.vector_scene.VectorSceneEncoder`, updated in place)
    and its inputs per sample, ``agents (N, A, Fa)`` and ``lanes (N, L, Fl)`` float32 aligned
    with the samples (``VectorSceneEncoder.featurize``). ``chunk`` samples go through the
    encoder at once outside training (validation)."""

    encoder: torch.nn.Module
    agents: np.ndarray
    lanes: np.ndarray
    chunk: int = 4096

    def tokens(self, rows: np.ndarray, device: Any) -> torch.Tensor:
        """``(len(rows), A + L, width)`` tokens of the samples ``rows``."""
        parts = []
        for s in range(0, len(rows), self.chunk):
            r = rows[s : s + self.chunk]
            a = torch.as_tensor(self.agents[r], device=device)
            m = torch.as_tensor(self.lanes[r], device=device)
            parts.append(self.encoder(a, m))
        return torch.cat(parts)


class _WithSceneEncoder(torch.nn.Module):
    """The predictor with the scene encoder in front of it: one module for DDP and AdamW."""

    def __init__(self, model: torch.nn.Module, scene_encoder: torch.nn.Module) -> None:
        super().__init__()
        self.model, self.scene_encoder = model, scene_encoder

    def forward(self, history: Any, command: Any, agents: Any, lanes: Any, keep: Any = None) -> Any:
        return self.model(history, command, self.scene_encoder(agents, lanes), keep)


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


@torch.no_grad()
def validation_cosine(
    pred: IntentPredictor,
    samples: IntentSamples,
    rows: np.ndarray,
    targets: torch.Tensor,
    cache: FeatureCache | None,
    device: torch.device | str = "cpu",
    vector: VectorScenes | None = None,
) -> float:
    """Mean token-wise cosine between predictions (clean views) and targets of ``rows``."""
    model = pred.model
    model.eval()
    scene = None
    if vector is not None:
        was = vector.encoder.training
        vector.encoder.eval()
        scene = vector.tokens(np.asarray(rows), device)
        vector.encoder.train(was)
    elif pred.config.use_images:
        scene, _ = cache.get(cache.rows([samples.ids[i] for i in rows]), np.zeros(len(rows), np.int64))  # type: ignore[union-attr]
        scene = scene.to(device)
    hist = torch.as_tensor(samples.history[rows], device=device)
    out = model(hist, torch.as_tensor(samples.command[rows], device=device), scene)
    return float(torch.nn.functional.cosine_similarity(out.float(), targets[rows].to(device), dim=-1).mean())


def train_intent(
    samples: IntentSamples,
    train_rows: np.ndarray,
    val_rows: np.ndarray,
    *,
    trajectory_encoder: Any,
    cache: FeatureCache | None = None,
    vector_scenes: VectorScenes | None = None,
    config: IntentConfig | None = None,
    train_config: IntentTrainConfig = IntentTrainConfig(),
    init: IntentPredictor | None = None,
    device: str = "cpu",
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    resume_with_changes: bool = False,
) -> IntentTrainResult:
    """Train (or continue ``init``) on ``device`` and return the predictor (the last epoch's, or
    with ``keep="best"`` the best validation cosine's); see the module docstring.

    Scene tokens come from ``cache`` (a frozen backbone's cached tokens) or, with
    ``vector_scenes``, from a vector scene encoder trained jointly with the predictor (its
    weights are updated in place and kept with the predictor's: last or best). ``resume``
    refuses a state saved with other training settings (naming them) unless
    ``resume_with_changes``, and one of another width with a ``CheckpointError``."""
    tc = train_config
    fp = trajectory_encoder.fingerprint
    if init is not None:
        init.check_space(fp)
    run = TrainRun.start(device, amp=tc.amp, seed=tc.seed)
    dev, world, precision = run.device, run.world, run.precision
    targets = torch.as_tensor(trajectory_encoder.encode(samples.future))  # frozen encoder: fixed targets
    if config is None:
        config = init.config if init is not None else IntentConfig.small()
    if config.latent_dim != targets.shape[-1]:
        raise ConfigError(
            f"latent_dim {config.latent_dim} is not the trajectory encoder's {targets.shape[-1]}"
        )
    if vector_scenes is not None:
        if cache is not None or not config.use_images:
            raise ConfigError("vector_scenes feed the scene tokens: give no cache, and use_images=True")
        width = int(getattr(vector_scenes.encoder, "token_dim", -1))
        if width != config.scene_dim:
            raise ConfigError(f"scene_dim {config.scene_dim} is not the vector scene encoder's {width}")
        n = len(samples.history)
        if len(vector_scenes.agents) != n or len(vector_scenes.lanes) != n:
            raise ConfigError(
                f"vector_scenes hold {len(vector_scenes.agents)} agent and {len(vector_scenes.lanes)} lane "
                f"rows for {n} samples"
            )
    elif config.use_images:
        if cache is None:
            raise ConfigError("a predictor that uses images needs a feature cache")
        if cache.token_dim != config.scene_dim:
            raise ConfigError(f"scene_dim {config.scene_dim} is not the cached tokens' {cache.token_dim}")
    backbone = None if cache is None or not config.use_images else cache.backbone
    pred = init or IntentPredictor.new(
        config,
        trajectory_fingerprint=fp,
        seed=tc.seed,
        backbone=backbone,
        backbone_fingerprint=None if backbone is None else cache.backbone_fingerprint,  # type: ignore[union-attr]
    )
    model = pred.model.to(dev)
    vector = vector_scenes
    # what the optimizer trains: the predictor, with the vector scene encoder in front of it
    trained = model if vector is None else _WithSceneEncoder(model, vector.encoder).to(dev)
    targets = targets.to(dev)
    opt = torch.optim.AdamW(trained.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    train_rows = np.asarray(train_rows)
    per_epoch = rt.steps_per_epoch(len(train_rows), tc.batch_size, world)
    total = tc.steps if tc.steps is not None else tc.epochs * per_epoch

    def loss(b: training.Batch) -> tuple[torch.Tensor, dict[str, float]]:
        batch = train_rows[b.rows]
        scene = keep = None
        if vector is None and config.use_images:
            views = b.rng.integers(0, cache.n_views, size=len(batch))  # type: ignore[union-attr]
            scene, keep = cache.get(cache.rows([samples.ids[i] for i in batch]), views)  # type: ignore[union-attr]
            scene, keep = scene.to(dev), keep.to(dev)
        hist = torch.as_tensor(samples.history[batch], device=dev)
        command = torch.as_tensor(samples.command[batch], device=dev)
        with b.autocast():
            if vector is not None:
                agents = torch.as_tensor(vector.agents[batch], device=dev)
                lanes = torch.as_tensor(vector.lanes[batch], device=dev)
                out = b.net(hist, command, agents, lanes)
            else:
                out = b.net(hist, command, scene, keep)
        return intent_loss(out.float(), targets[torch.as_tensor(batch, device=dev)])

    def validate() -> dict[str, float]:
        return {"val_cos": validation_cosine(pred, samples, val_rows, targets, cache, dev, vector)}

    stage = Stage(
        name="train-intent", module=trained, optimizer=opt, loss=loss, evaluate=validate, metric="val_cos",
        n_train=len(train_rows), batch_size=tc.batch_size, steps=total, seed=tc.seed, clip=tc.clip,
        settings=asdict(tc), eval_every=tc.eval_every, keep=tc.keep, record_steps=True,
        resume_free=(*rt.RESUME_FREE_SETTINGS, "epochs", "steps"),  # a constant rate: it may be extended
    )  # fmt: skip
    fit = training.fit(stage, run, run_dir=run_dir, resume=resume, resume_with_changes=resume_with_changes,
                       progress=progress)  # fmt: skip
    step, best_step, best_cos = fit.steps, fit.best_step, fit.best
    trained.to("cpu")  # checkpoints and queries on the host; move it for GPU inference
    trained.eval()
    pred.extra = {
        "training": {
            "best_step": best_step,
            "best_val_cos": best_cos,
            "steps": step,
            "precision": precision,
            "device": str(dev),
            "world_size": world.size,
            **asdict(tc),
        }
    }
    if vector is not None and hasattr(vector.encoder, "fingerprint"):  # trained with it: named
        pred.extra["training"]["scene_encoder"] = {
            **getattr(vector.encoder, "identity", {}),
            "fingerprint": vector.encoder.fingerprint,
            "trained_with_the_predictor": True,
        }
    return IntentTrainResult(
        predictor=pred,
        steps=step,
        seconds=fit.seconds,
        best_step=best_step,
        best_val_cos=best_cos,
        initial_val_cos=fit.initial,
        losses=fit.step_losses,
    )


__all__ = [
    "IntentSamples",
    "IntentTrainConfig",
    "IntentTrainResult",
    "VectorScenes",
    "train_intent",
    "FingerprintMismatchError",
]
