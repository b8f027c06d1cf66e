"""Scene-token backbones: anything that turns a scene into tokens ``(B, N, D)``.

:class:`VJEPA2Backbone` runs ``transformers``' ``VJEPA2Model`` (frozen, eval mode, no
gradients) on 4 camera frames. Weights are only ever read from a local directory or the local
Hugging Face cache (``local_files_only=True``): no hub is reachable from these machines, and a
planner must not download at run time. Without local weights the backbone is randomly
initialised with the published configuration of the named checkpoint and says so: a warning
now, and ``pretrained=False`` in its identity, which every feature cache, checkpoint and report
records.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F

from trajmem.encoders.base import fingerprint_of
from trajmem.errors import ConfigError, ShapeError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Published sizes of the V-JEPA 2 encoders (hidden size, layers, heads, crop), used to build a
#: randomly initialised stand-in when no local weights exist.
VJEPA2_SIZES: dict[str, dict[str, int]] = {
    "facebook/vjepa2-vitl-fpc64-256": {
        "hidden_size": 1024,
        "num_hidden_layers": 24,
        "num_attention_heads": 16,
        "crop_size": 256,
    },
    "facebook/vjepa2-vith-fpc64-256": {
        "hidden_size": 1280,
        "num_hidden_layers": 32,
        "num_attention_heads": 16,
        "crop_size": 256,
    },
    "facebook/vjepa2-vitg-fpc64-256": {
        "hidden_size": 1408,
        "num_hidden_layers": 40,
        "num_attention_heads": 22,
        "crop_size": 256,
    },
    "facebook/vjepa2-vitg-fpc64-384": {
        "hidden_size": 1408,
        "num_hidden_layers": 40,
        "num_attention_heads": 22,
        "crop_size": 384,
    },
}


class RandomBackboneWarning(UserWarning):
    """A backbone runs with random weights: its tokens carry no learned visual meaning."""


@runtime_checkable
class SceneBackbone(Protocol):
    """A source of scene tokens. ``identity`` (JSON-able: class, name, config, ``pretrained``)
    and ``fingerprint`` are recorded by every cache and checkpoint built on it."""

    token_dim: int
    identity: dict[str, Any]
    fingerprint: str

    def tokens(self, inputs: Any) -> torch.Tensor: ...


#: How frames become squares: ``"crop"`` (V-JEPA 2's video processor: the shortest edge
#: resized, then a centre crop, which keeps about half of a 1920-wide frame) or ``"resize"``
#: (the paper's plain resize of the whole frame to S × S).
RESIZE_MODES = ("crop", "resize")


def preprocess_frames(frames: object, *, crop_size: int = 256, mode: str = "crop") -> torch.Tensor:
    """Camera frames → ``(B, F, 3, S, S)`` float32 pixel values. ``mode="crop"``: as V-JEPA 2's
    video processor prepares them — bilinear resize of the shortest edge to ``crop_size·256/224``,
    centre crop to ``crop_size``; ``mode="resize"``: the paper's bilinear resize of the whole
    frame to ``crop_size × crop_size``. Then rescale by 1/255, ImageNet mean and std. Grayscale
    frames are repeated to three channels.

    ``frames``: ``(B, F, H, W)`` grayscale or ``(B, F, H, W, 3)`` RGB, uint8 (0..255) or float
    in 0..255, numpy or torch.
    """
    if mode not in RESIZE_MODES:
        raise ConfigError(f"mode must be one of {RESIZE_MODES}, got {mode!r}")
    x = frames if isinstance(frames, torch.Tensor) else torch.as_tensor(np.asarray(frames))
    if x.dim() == 4:
        x = x[..., None]
    if x.dim() != 5 or x.shape[-1] not in (1, 3):
        raise ShapeError(f"frames must be (B, F, H, W) or (B, F, H, W, 3), got {tuple(x.shape)}")
    if not (x.dtype == torch.uint8 or x.is_floating_point()):
        raise ConfigError(f"frames must be uint8 or float in 0..255, got {x.dtype}")
    b, f, h, w, c = x.shape
    if min(h, w) < 2:
        raise ShapeError(f"frames of {h}x{w} pixels are too small")
    x = x.to(torch.float32)
    if not torch.isfinite(x).all():
        raise ConfigError("frames hold NaN or infinite values")
    x = x.permute(0, 1, 4, 2, 3).reshape(b * f, c, h, w)
    if c == 1:
        x = x.expand(-1, 3, -1, -1)
    if mode == "resize":
        x = F.interpolate(
            x, size=(crop_size, crop_size), mode="bilinear", align_corners=False, antialias=True
        )
        x = x / 255.0
    else:
        short = int(crop_size * 256 / 224)
        scale = short / min(h, w)
        size = (max(crop_size, round(h * scale)), max(crop_size, round(w * scale)))
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        top, left = (size[0] - crop_size) // 2, (size[1] - crop_size) // 2
        x = x[:, :, top : top + crop_size, left : left + crop_size] / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std).reshape(b, f, 3, crop_size, crop_size).contiguous()


class VJEPA2Backbone:
    """A frozen ``VJEPA2Model``: ``tokens(pixel_values (B, F, 3, S, S))`` → ``(B, N, D)`` with
    ``N = F/tubelet · (S/patch)²`` (512 tokens of 1,024 for ViT-L on 4 frames at 256²)."""

    def __init__(self, model: Any, *, name: str, pretrained: bool, source: str) -> None:
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        cfg = model.config
        self.name = name
        self.pretrained = bool(pretrained)
        self.crop_size = int(cfg.crop_size)
        self.token_dim = int(cfg.hidden_size)
        self.tubelet = int(cfg.tubelet_size)
        self.identity = {
            "class": "VJEPA2Backbone",
            "name": name,
            "source": source,
            "pretrained": self.pretrained,
            "config": {
                k: v for k, v in sorted(cfg.to_dict().items()) if isinstance(v, (int, float, str, bool))
            },
        }
        self._fingerprint: str | None = None

    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str,
        *,
        cache_dir: str | None = None,
        local_files_only: bool | None = None,
        random_init: bool = False,
    ) -> VJEPA2Backbone:
        """Load V-JEPA 2 weights through transformers' ``VJEPA2Model.from_pretrained``: a local
        directory, or a checkpoint name resolved the way Hugging Face resolves it — from the local
        cache, and from the hub unless ``HF_HUB_OFFLINE=1`` is set or ``local_files_only=True``
        (``None``: Hugging Face's own setting decides).

        Weights that cannot be found raise :class:`~trajmem.errors.ConfigError`, never a silent
        random backbone. ``random_init=True`` asks for one instead: a randomly initialised model
        of the checkpoint's published size (seed 42), with a :class:`RandomBackboneWarning`, and
        ``pretrained: false`` recorded in every cache and checkpoint made with it."""
        from transformers import VJEPA2Config, VJEPA2Model

        kwargs: dict[str, Any] = {"cache_dir": cache_dir}
        if local_files_only is not None:
            kwargs["local_files_only"] = bool(local_files_only)
        try:
            model = VJEPA2Model.from_pretrained(name_or_path, **kwargs)
            return cls(model, name=str(name_or_path), pretrained=True, source="pretrained weights")
        except (OSError, ValueError) as exc:
            reason = " ".join(str(exc).split())[:240]
        sizes = VJEPA2_SIZES.get(str(name_or_path))
        if not random_init:
            offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0")
            offline_note = "HF_HUB_OFFLINE is set; " if offline else ""
            raise ConfigError(
                f"no V-JEPA 2 weights found for {name_or_path!r} ({offline_note}{reason}); give a local "
                "directory or a reachable checkpoint name, or pass random_init=True for a randomly "
                "initialised backbone of the published size"
            )
        if sizes is None:
            raise ConfigError(
                f"no V-JEPA 2 weights for {name_or_path!r} ({reason}) and no published size is known "
                f"for that name to initialise randomly; known names: {sorted(VJEPA2_SIZES)}"
            )
        warnings.warn(
            f"V-JEPA 2 weights {name_or_path!r} are not available ({reason}); the backbone is "
            "RANDOMLY INITIALISED (seed 42, random_init=True) and its tokens carry no learned visual "
            "meaning.",
            RandomBackboneWarning,
            stacklevel=2,
        )
        torch.manual_seed(42)
        model = VJEPA2Model(VJEPA2Config(**sizes))  # type: ignore[arg-type]
        return cls(model, name=str(name_or_path), pretrained=False, source="random init (random_init=True)")

    @classmethod
    def from_config(cls, config: Any, *, seed: int = 42, name: str = "vjepa2-from-config") -> VJEPA2Backbone:
        """A randomly initialised ``VJEPA2Model`` of ``config`` (a ``VJEPA2Config``): small test
        models that run the real class and code path."""
        from transformers import VJEPA2Model

        torch.manual_seed(seed)
        return cls(VJEPA2Model(config), name=name, pretrained=False, source=f"random init (seed {seed})")

    @classmethod
    def small(cls, *, seed: int = 42) -> VJEPA2Backbone:
        """A CPU-sized random ``VJEPA2Model`` (hidden 256, 4 blocks, 4 heads, 256² crops, 512
        tokens for 4 frames): the default of the commands and benchmarks here, where no real
        weights are reachable."""
        from transformers import VJEPA2Config

        cfg = VJEPA2Config(
            hidden_size=256,
            num_hidden_layers=4,
            num_attention_heads=4,
            crop_size=256,
            frames_per_clip=4,
            pred_hidden_size=64,
            pred_num_hidden_layers=1,
            pred_num_attention_heads=4,
        )
        return cls.from_config(cfg, seed=seed, name="vjepa2-small-random")

    @property
    def fingerprint(self) -> str:
        """``sha256:`` of the identity and every weight (computed once)."""
        if self._fingerprint is None:
            weights = {k: v.detach().float().numpy() for k, v in self.model.state_dict().items()}
            self._fingerprint = fingerprint_of(json.loads(json.dumps(self.identity)), weights)
        return self._fingerprint

    def n_tokens(self, frames: int) -> int:
        return (frames // self.tubelet) * (self.crop_size // int(self.model.config.patch_size)) ** 2

    @torch.no_grad()
    def tokens(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """``(B, F, 3, S, S)`` preprocessed frames (see :func:`preprocess_frames`) → tokens
        ``(B, N, D)`` float32."""
        if pixel_values.dim() != 5 or pixel_values.shape[2] != 3 or pixel_values.shape[-1] != self.crop_size:
            raise ShapeError(
                f"pixel values must be (B, F, 3, {self.crop_size}, {self.crop_size}), "
                f"got {tuple(pixel_values.shape)}"
            )
        if pixel_values.shape[1] % self.tubelet:
            raise ShapeError(
                f"{pixel_values.shape[1]} frames is not a multiple of the tubelet size {self.tubelet}"
            )
        return self.model.get_vision_features(pixel_values.to(torch.float32)).float()
