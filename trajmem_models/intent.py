"""The JEPA intent predictor: scene tokens, ego history and driving command → the latent
``(8, D)`` of the future trajectory in the frozen trajectory encoder's space.

Tokens of one sequence, through pre-norm Transformer blocks: 8 learned future-time queries,
4 history poses (x/64, y/64, heading, each with a learned time embedding; a masked pose is a
learned mask token), one command token (NAVSIM's one-hot of 4), and the scene tokens of any
:class:`~trajmem_models.backbones.SceneBackbone` projected to the model width. The outputs of
the 8 queries, normalised and projected, are the prediction. ``use_images=False`` drops the
scene tokens: the history-and-command-only baseline.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import trajmem
from trajmem.errors import ConfigError, FingerprintMismatchError, ShapeError
from trajmem.storage import atomic

COORD_SCALE = 64.0


@dataclass(frozen=True)
class IntentConfig:
    """Sizes of the predictor (the paper's by default: 24 blocks, width 1024, 16 heads)."""

    scene_dim: int = 1024
    latent_dim: int = 1024
    horizon: int = 8
    history: int = 4
    n_commands: int = 4
    width: int = 1024
    depth: int = 24
    heads: int = 16
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    use_images: bool = True

    def __post_init__(self) -> None:
        for name in (
            "scene_dim",
            "latent_dim",
            "horizon",
            "history",
            "n_commands",
            "width",
            "depth",
            "heads",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"IntentConfig.{name} must be a positive integer, got {v!r}")
        if self.width % self.heads:
            raise ConfigError(f"width {self.width} must be divisible by heads {self.heads}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout!r}")

    @staticmethod
    def small(**overrides: Any) -> IntentConfig:
        """A CPU-sized variant: width 128, 4 blocks, 4 heads."""
        return replace(IntentConfig(), **{"width": 128, "depth": 4, "heads": 4, **overrides})


class IntentModel(nn.Module):
    def __init__(self, cfg: IntentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.queries = nn.Parameter(torch.randn(cfg.horizon, w) * 0.02)
        self.hist_in = nn.Linear(3, w)
        self.hist_time = nn.Parameter(torch.randn(cfg.history, w) * 0.02)
        self.hist_mask = nn.Parameter(torch.randn(w) * 0.02)
        self.command = nn.Linear(cfg.n_commands, w)
        self.scene_norm = nn.LayerNorm(cfg.scene_dim)
        self.scene_in = nn.Linear(cfg.scene_dim, w)
        self.type_emb = nn.Parameter(torch.randn(4, w) * 0.02)  # query, history, command, scene
        layer = nn.TransformerEncoderLayer(
            d_model=w,
            nhead=cfg.heads,
            dim_feedforward=int(cfg.mlp_ratio * w),
            dropout=cfg.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(w)
        self.head = nn.Linear(w, cfg.latent_dim)

    def forward(
        self,
        history: torch.Tensor,
        command: torch.Tensor,
        scene: torch.Tensor | None = None,
        history_keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``history (B, 4, 3)`` ego frame, ``command (B,)`` int in 0..3, ``scene (B, N, Ds)``,
        ``history_keep (B, 4)`` bool (False: masked) → ``(B, 8, latent_dim)``."""
        cfg = self.cfg
        b = history.shape[0]
        xyh = torch.cat([history[..., :2] / COORD_SCALE, history[..., 2:3]], dim=-1).float()
        h = self.hist_in(xyh) + self.hist_time
        if history_keep is not None:
            h = torch.where(history_keep[..., None], h, self.hist_mask.expand_as(h))
        c = self.command(nn.functional.one_hot(command.long(), cfg.n_commands).float())[:, None]
        parts = [
            self.queries.expand(b, -1, -1) + self.type_emb[0],
            h + self.type_emb[1],
            c + self.type_emb[2],
        ]
        if cfg.use_images:
            if scene is None:
                raise ConfigError("this predictor uses images: pass scene tokens")
            parts.append(self.scene_in(self.scene_norm(scene.float())) + self.type_emb[3])
        x = self.blocks(torch.cat(parts, dim=1))
        return self.head(self.out_norm(x[:, : cfg.horizon]))


@dataclass
class IntentBatch:
    """Inputs of :meth:`IntentPredictor.produce`: ``history (B, 4, 3)`` (t−1.5 … t, ego
    frame), ``command (B,)`` int (0 left, 1 straight, 2 right, 3 unknown), ``scene (B, N, D)``
    scene tokens (``None`` for a predictor without images), ``history_keep (B, 4)`` optional."""

    history: Any
    command: Any
    scene: Any = None
    history_keep: Any = None


class IntentPredictor:
    """A :class:`trajmem.QueryProducer`: the model, bound to one trajectory encoder's space."""

    name = "intent"

    def __init__(
        self,
        model: IntentModel,
        *,
        trajectory_fingerprint: str,
        backbone: dict[str, Any] | None = None,
        backbone_fingerprint: str | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        self.model = model
        self.config = model.cfg
        self.trajectory_fingerprint = trajectory_fingerprint
        self.backbone = backbone
        self.backbone_fingerprint = backbone_fingerprint
        self.extra = dict(extra or {})

    @classmethod
    def new(
        cls, config: IntentConfig, *, trajectory_fingerprint: str, seed: int = 42, **kw: Any
    ) -> IntentPredictor:
        torch.manual_seed(seed)
        return cls(IntentModel(config), trajectory_fingerprint=trajectory_fingerprint, **kw)

    def check_space(self, fingerprint: str) -> None:
        if fingerprint != self.trajectory_fingerprint:
            raise FingerprintMismatchError(
                "this intent predictor predicts latents of trajectory encoder "
                f"{self.trajectory_fingerprint}, "
                f"not of {fingerprint}: retrain it against that encoder"
            )

    @torch.no_grad()
    def predict(self, batch: IntentBatch) -> torch.Tensor:
        self.model.eval()
        history = torch.as_tensor(np.asarray(batch.history, np.float32))
        if history.dim() != 3 or history.shape[1:] != (self.config.history, 3):
            raise ShapeError(f"history must be (B, {self.config.history}, 3), got {tuple(history.shape)}")
        command = torch.as_tensor(np.asarray(batch.command)).long()
        if (
            command.shape != (len(history),)
            or (command < 0).any()
            or (command >= self.config.n_commands).any()
        ):
            raise ShapeError(
                f"command must be (B,) ints in 0..{self.config.n_commands - 1}, got {command.tolist()}"
            )
        scene = None if batch.scene is None else torch.as_tensor(batch.scene).float()
        keep = None if batch.history_keep is None else torch.as_tensor(np.asarray(batch.history_keep, bool))
        return self.model(history, command, scene, keep)

    def produce(self, batch: IntentBatch) -> trajmem.Query:
        """Predicted latents ``(B, 8, D)`` as a :class:`trajmem.Query` in the encoder's space."""
        return trajmem.Query(self.predict(batch).numpy().astype(np.float32), self.trajectory_fingerprint)

    # -- checkpoints ------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        """``model.safetensors`` + ``config.json`` (no pickle), written atomically per file."""
        from safetensors.torch import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().contiguous() for k, v in self.model.state_dict().items()}
        atomic.write_file(d / "model.safetensors", lambda p: save_file(weights, str(p)))
        meta = {
            "format": "trajmem-intent-predictor",
            "config": asdict(self.config),
            "trajectory_fingerprint": self.trajectory_fingerprint,
            "backbone": self.backbone,
            "backbone_fingerprint": self.backbone_fingerprint,
            "backbone_pretrained": None if self.backbone is None else bool(self.backbone.get("pretrained")),
            **self.extra,
        }
        atomic.write_text(d / "config.json", json.dumps(meta, indent=1, default=str))
        return d

    @classmethod
    def load(cls, directory: str | Path, *, trajectory_fingerprint: str | None = None) -> IntentPredictor:
        """Load a checkpoint; with ``trajectory_fingerprint``, refuse one trained for another
        trajectory encoder."""
        from safetensors.torch import load_file

        d = Path(directory)
        if not (d / "config.json").exists() or not (d / "model.safetensors").exists():
            raise ConfigError(
                f"{str(d)!r} is not an intent-predictor checkpoint (config.json + model.safetensors)"
            )
        meta = json.loads((d / "config.json").read_text())
        if meta.get("format") != "trajmem-intent-predictor":
            raise ConfigError(f"{str(d)!r}: not an intent-predictor checkpoint ({meta.get('format')!r})")
        model = IntentModel(IntentConfig(**meta["config"]))
        model.load_state_dict(load_file(str(d / "model.safetensors")))
        extra = {
            k: v
            for k, v in meta.items()
            if k
            not in {
                "format",
                "config",
                "trajectory_fingerprint",
                "backbone",
                "backbone_fingerprint",
                "backbone_pretrained",
            }
        }
        pred = cls(
            model,
            trajectory_fingerprint=meta["trajectory_fingerprint"],
            backbone=meta.get("backbone"),
            backbone_fingerprint=meta.get("backbone_fingerprint"),
            extra=extra,
        )
        if trajectory_fingerprint is not None:
            pred.check_space(trajectory_fingerprint)
        return pred
