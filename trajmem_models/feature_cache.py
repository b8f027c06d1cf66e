"""A cache of frozen-backbone scene tokens, so that training never re-runs the backbone.

One HDF5 file: for every sample id, the clean view and ``n_augmented`` augmented views (fixed
and seeded when the cache is built), each with its frame mask and the paired history-pose
mask. Augmentations, per view:

- temporal frame masking with probability 0.3: one to three of the four frames (uniformly)
  are blanked (set to the normalised mean, i.e. zero) and their paired history poses masked;
- random erasing with probability 0.2: one rectangle of 2–33 % of the image area, aspect ratio
  0.3–3.3 (torchvision's defaults), zeroed in every frame.

The file records the backbone's identity and fingerprint; opening it for another backbone is
refused. It is written to a temporary sibling and renamed into place.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from tqdm.auto import tqdm

from trajmem.errors import ConfigError, FingerprintMismatchError
from trajmem.storage import atomic

FORMAT = "trajmem-feature-cache"
VERSION = 1


@dataclass(frozen=True)
class AugmentConfig:
    n_augmented: int = 4
    frame_mask_p: float = 0.3
    max_masked_frames: int = 3
    erase_p: float = 0.2
    erase_scale: tuple[float, float] = (0.02, 0.33)
    erase_ratio: tuple[float, float] = (0.3, 3.3)
    seed: int = 42


def view_masks(n_frames: int, cfg: AugmentConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(frame_keep (V, F) bool, erase (V, 4) float)`` for the clean view and ``n_augmented``
    augmented ones; ``erase`` rows are ``(top, left, height, width)`` fractions, or −1 for none."""
    v = 1 + cfg.n_augmented
    keep = np.ones((v, n_frames), dtype=bool)
    erase = np.full((v, 4), -1.0)
    for i in range(1, v):
        if rng.random() < cfg.frame_mask_p:
            m = int(rng.integers(1, min(cfg.max_masked_frames, n_frames - 1) + 1))
            keep[i, rng.choice(n_frames, size=m, replace=False)] = False
        if rng.random() < cfg.erase_p:
            area = rng.uniform(*cfg.erase_scale)
            ratio = np.exp(rng.uniform(np.log(cfg.erase_ratio[0]), np.log(cfg.erase_ratio[1])))
            h, w = min(1.0, np.sqrt(area * ratio)), min(1.0, np.sqrt(area / ratio))
            erase[i] = (rng.uniform(0, 1 - h), rng.uniform(0, 1 - w), h, w)
    return keep, erase


def apply_view(pixels: torch.Tensor, keep: np.ndarray, erase: np.ndarray) -> torch.Tensor:
    """One view of preprocessed frames ``(F, 3, S, S)``: masked frames and the erased box set
    to zero (the normalised mean)."""
    x = pixels.clone()
    x[torch.as_tensor(~keep)] = 0.0
    if erase[0] >= 0:
        s = x.shape[-1]
        t, left, h, w = (int(round(v * s)) for v in erase)
        x[:, :, t : t + max(1, h), left : left + max(1, w)] = 0.0
    return x


def build_feature_cache(
    path: str | Path,
    backbone: Any,
    ids: Sequence[str],
    pixels: Callable[[int], torch.Tensor],
    *,
    augment: AugmentConfig = AugmentConfig(),
    dtype: str = "float16",
    progress: bool = True,
) -> Path:
    """Run ``backbone`` once per view of every sample and store the tokens.

    ``pixels(i)`` returns sample ``i``'s preprocessed frames ``(F, 3, S, S)``. Stored:
    ``tokens (N, V, n_tokens, D)`` (``dtype``), ``frame_keep (N, V, F)``, ``erase (N, V, 4)``.
    """
    path = Path(path)
    ids = [str(i) for i in ids]
    if len(set(ids)) != len(ids):
        raise ConfigError("sample ids of a feature cache must be unique")
    rng = np.random.default_rng(augment.seed)

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            tok_ds = keep_ds = erase_ds = None
            for i in tqdm(range(len(ids)), desc="feature cache", disable=not progress):
                px = pixels(i)
                keep, erase = view_masks(px.shape[0], augment, rng)
                views = torch.stack([apply_view(px, keep[v], erase[v]) for v in range(len(keep))])
                tok = backbone.tokens(views).numpy()
                if tok_ds is None:
                    v, n, d = tok.shape
                    tok_ds = f.create_dataset("tokens", (len(ids), v, n, d), dtype=dtype, chunks=(1, v, n, d))
                    keep_ds = f.create_dataset("frame_keep", (len(ids), v, px.shape[0]), dtype=bool)
                    erase_ds = f.create_dataset("erase", (len(ids), v, 4), dtype="f8")
                tok_ds[i] = tok.astype(dtype)
                keep_ds[i] = keep
                erase_ds[i] = erase
            f.create_dataset("ids", data=np.array(ids, dtype=h5py.string_dtype()))
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            f.attrs["backbone"] = json.dumps(backbone.identity, sort_keys=True)
            f.attrs["backbone_fingerprint"] = backbone.fingerprint
            f.attrs["augment"] = json.dumps(augment.__dict__)

    atomic.write_file(path, write)
    return path


class FeatureCache:
    """Read access to a cache written by :func:`build_feature_cache` (held in memory)."""

    def __init__(self, path: str | Path, *, backbone_fingerprint: str | None = None) -> None:
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"no feature cache at {str(path)!r}")
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise ConfigError(f"{str(path)!r} is not a trajmem feature cache")
            if int(f.attrs["version"]) != VERSION:
                raise ConfigError(
                    f"{str(path)!r}: feature cache version {f.attrs['version']} is not {VERSION}"
                )
            self.backbone = json.loads(f.attrs["backbone"])
            self.backbone_fingerprint = str(f.attrs["backbone_fingerprint"])
            if backbone_fingerprint is not None and backbone_fingerprint != self.backbone_fingerprint:
                raise FingerprintMismatchError(
                    f"{str(path)!r} holds tokens of backbone {self.backbone_fingerprint}, not "
                    f"{backbone_fingerprint}: rebuild the cache for this backbone"
                )
            self.ids = [s.decode() if isinstance(s, bytes) else str(s) for s in f["ids"][()]]
            self.tokens = np.asarray(f["tokens"][()], dtype=np.float32)
            self.frame_keep = np.asarray(f["frame_keep"][()])
            self.erase = np.asarray(f["erase"][()])
        self.path = path
        self.pretrained = bool(self.backbone.get("pretrained", False))
        self._row = {s: i for i, s in enumerate(self.ids)}

    @classmethod
    def from_arrays(
        cls,
        ids: Sequence[str],
        tokens: np.ndarray,
        *,
        backbone: dict[str, Any],
        backbone_fingerprint: str,
        frame_keep: np.ndarray | None = None,
    ) -> FeatureCache:
        """An in-memory cache of ``tokens (N, V, n, D)`` (e.g. from the vector scene encoder)."""
        self = cls.__new__(cls)
        self.ids = [str(i) for i in ids]
        self.tokens = np.asarray(tokens, np.float32)
        if self.tokens.ndim != 4 or len(self.tokens) != len(self.ids):
            raise ConfigError(f"tokens must be (N={len(self.ids)}, V, n, D), got {self.tokens.shape}")
        n, v = self.tokens.shape[:2]
        self.frame_keep = np.ones((n, v, 4), bool) if frame_keep is None else np.asarray(frame_keep, bool)
        self.erase = np.full((n, v, 4), -1.0)
        self.backbone, self.backbone_fingerprint = dict(backbone), backbone_fingerprint
        self.path = Path("<memory>")
        self.pretrained = bool(self.backbone.get("pretrained", False))
        self._row = {s: i for i, s in enumerate(self.ids)}
        return self

    @property
    def n_views(self) -> int:
        return self.tokens.shape[1]

    def rows(self, ids: Sequence[str]) -> np.ndarray:
        try:
            return np.array([self._row[str(i)] for i in ids], dtype=np.int64)
        except KeyError as exc:
            raise ConfigError(
                f"sample {exc.args[0]!r} is not in the feature cache {str(self.path)!r}"
            ) from None

    def get(self, rows: np.ndarray, views: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(tokens (B, N, D) float32, frame_keep (B, F) bool)`` of view ``views[b]`` of row
        ``rows[b]``."""
        return torch.from_numpy(self.tokens[rows, views]), torch.from_numpy(self.frame_keep[rows, views])
