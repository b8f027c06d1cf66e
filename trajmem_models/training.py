"""Training the intent predictor (Stage 2) against a frozen trajectory encoder, from cached
scene tokens.

The paper's recipe by default: AdamW (lr 1e-5, weight decay 0.05), 8 samples per GPU, 10
epochs, the last epoch's weights (``keep="best"``: the best validation cosine instead), dropout
0.1 (in the model), gradient clipping 1.0, bf16 autocast where the device supports it, seed 42.
Each step draws, per sample, one of its cached views (clean or augmented, with the paired
history poses masked), from a generator seeded by (seed, epoch, rank). Under ``torchrun`` every
process trains on its share of each epoch (a ``DistributedSampler``) in DDP — NCCL on CUDA,
gloo on the CPU — and the InfoNCE targets are gathered across processes; rank 0 logs, shows
progress and writes the training state after every epoch (``run_dir``; ``resume=True``
continues exactly).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from trajmem import torch_runtime as rt
from trajmem.errors import ConfigError, FingerprintMismatchError
from trajmem.util import bar_disable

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
    dev = rt.resolve_device(device)
    world = rt.init_distributed(dev)
    rt.seed_everything(tc.seed)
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
    net = rt.wrap_ddp(trained, dev)
    opt = torch.optim.AdamW(trained.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    precision = rt.precision_for(dev, tc.amp)
    train_rows = np.asarray(train_rows)
    per_epoch = rt.steps_per_epoch(len(train_rows), tc.batch_size, world)
    total = tc.steps if tc.steps is not None else tc.epochs * per_epoch
    epochs = -(-total // per_epoch)
    eval_every = tc.eval_every or per_epoch
    init_cos = best_cos = validation_cosine(pred, samples, val_rows, targets, cache, dev, vector_scenes)
    best_state = {k: v.detach().clone() for k, v in trained.state_dict().items()}
    best_step, step, first_epoch, losses = 0, 0, 0, []
    states = None if run_dir is None else Path(run_dir)
    skip = 0
    if resume:
        st, first_epoch, skip = rt.resume_point(  # a constant rate: the run may be extended
            states, device=dev, train_config=asdict(tc), allow_changes=resume_with_changes,
            free=(*rt.RESUME_FREE_SETTINGS, "epochs", "steps"),
        )  # fmt: skip
        rt.load_module_state(trained, st["model"], "the saved intent predictor")
        opt.load_state_dict(st["optimizer"])
        step = int(st["step"])
        best_state, best_cos, best_step = st["best"], float(st["best_cos"]), int(st["best_step"])
        init_cos, losses = float(st["initial_cos"]), list(st["losses"])
    t0 = time.perf_counter()
    bar = tqdm(total=total, initial=step, desc="train-intent", disable=bar_disable(progress and world.main))
    pace = rt.Pace("train-intent", total, done=step, epochs=epochs - first_epoch, states=states,
                   enabled=progress and world.main)  # fmt: skip

    def state(epoch: int) -> dict[str, Any]:
        return {
            "model": trained.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "epoch": epoch,
            "best": best_state,
            "best_cos": best_cos,
            "best_step": best_step,
            "initial_cos": init_cos,
            "losses": losses,
            "train_config": asdict(tc),
            "precision": precision,
        }

    ctl = rt.DeferredInterrupt(states is not None and world.size == 1).install()
    try:
        for epoch in range(first_epoch, epochs):
            if step >= total:
                break
            views_rng = np.random.default_rng([tc.seed, epoch, world.rank])
            batches = rt.epoch_batches(len(train_rows), tc.batch_size, epoch=epoch, seed=tc.seed, world=world)
            for b, idx in enumerate(batches):
                batch = train_rows[idx]
                if cache is not None and config.use_images:
                    views = views_rng.integers(0, cache.n_views, size=len(batch))
                if epoch == first_epoch and b < skip:
                    continue  # done before the interruption this run resumes from
                trained.train()
                scene = keep = None
                if vector is None and config.use_images:
                    scene, keep = cache.get(cache.rows([samples.ids[i] for i in batch]), views)  # type: ignore[union-attr]
                    scene, keep = scene.to(dev), keep.to(dev)
                hist = torch.as_tensor(samples.history[batch], device=dev)
                command = torch.as_tensor(samples.command[batch], device=dev)
                with rt.autocast(dev, precision):
                    if vector is not None:
                        agents = torch.as_tensor(vector.agents[batch], device=dev)
                        lanes = torch.as_tensor(vector.lanes[batch], device=dev)
                        out = net(hist, command, agents, lanes)
                    else:
                        out = net(hist, command, scene, keep)
                loss, parts = intent_loss(out.float(), targets[torch.as_tensor(batch, device=dev)])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(trained.parameters(), tc.clip)
                opt.step()
                step += 1
                losses.append(parts)
                bar.update(1)
                pace.step()
                bar.set_postfix(loss=f"{parts['total']:.4f}", best_val_cos=f"{best_cos:.4f}")
                if step % eval_every == 0 or step == total:
                    cos = validation_cosine(pred, samples, val_rows, targets, cache, dev, vector)
                    if cos > best_cos:
                        best_cos, best_step = cos, step
                        best_state = {k: v.detach().clone() for k, v in trained.state_dict().items()}
                if ctl.requested and states is not None:  # Ctrl-C: keep where we are, then stop
                    rt.save_state(states / rt.interrupted_name(epoch), {**state(epoch), "batch": b + 1})
                    raise KeyboardInterrupt
                if step >= total:
                    break
            if states is not None and world.main:
                rt.save_state(states / f"epoch-{epoch:04d}", state(epoch))
                rt.drop_interrupted(states)
    except KeyboardInterrupt:
        pace.interrupted(step)
        raise
    finally:
        ctl.restore()
    bar.close()
    if tc.keep == "best":
        trained.load_state_dict(best_state)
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
    "VectorScenes",
    "train_intent",
    "FingerprintMismatchError",
]
