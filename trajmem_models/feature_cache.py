"""A cache of frozen-backbone scene tokens, so that training never re-runs the backbone.

HDF5 files (one, or shards ``shard-NNNNN.h5`` with an ``index.json`` for large sets): for every
sample id, the clean view and ``n_augmented`` augmented views (fixed and seeded when the cache
is built), each with its frame mask and the paired history-pose mask. Augmentations, per view:

- temporal frame masking with probability 0.3: one to three of the four frames (uniformly)
  are blanked (set to the normalised mean, i.e. zero) and their paired history poses masked;
- random erasing with probability 0.2: per frame its own rectangle of 2–33 % of the image area,
  aspect ratio 0.3–3.3 (torchvision's defaults), zeroed (the paper's per-frame erasing).

Augmented views are cached, not made online: V-JEPA 2's tokens mix frames (tubelets of two)
and pixels, so no masking of the cached clean tokens equals a masked input.

Tokens are stored in float16 or bfloat16 (as uint16 bit patterns; HDF5 has no bfloat16), their
dtype recorded, one chunk per sample. :class:`FeatureCache` reads the samples a batch asks for
and nothing else (never the whole file), in every process and DataLoader worker with its own
file handle; :class:`FeatureDataset` is a ``torch.utils.data.Dataset`` over it. Each file records
the backbone's identity and fingerprint; opening it for another backbone is refused. Files are
written to a temporary sibling and renamed into place.
"""

from __future__ import annotations

import json
import os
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
from trajmem.util import bar_disable

FORMAT = "trajmem-feature-cache"
VERSION = 2
READS = (1, 2)
TOKEN_DTYPES = ("float16", "bfloat16", "float32")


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
    """``(frame_keep (V, F) bool, erase (V, F, 4) float)`` for the clean view and ``n_augmented``
    augmented ones; ``erase[v, f]`` is frame ``f``'s ``(top, left, height, width)`` box as
    fractions of the image, or −1 for none (an erased view has a box of its own per frame)."""
    v = 1 + cfg.n_augmented
    keep = np.ones((v, n_frames), dtype=bool)
    erase = np.full((v, n_frames, 4), -1.0)
    for i in range(1, v):
        if rng.random() < cfg.frame_mask_p:
            m = int(rng.integers(1, min(cfg.max_masked_frames, n_frames - 1) + 1))
            keep[i, rng.choice(n_frames, size=m, replace=False)] = False
        if rng.random() < cfg.erase_p:
            for f in range(n_frames):
                area = rng.uniform(*cfg.erase_scale)
                ratio = np.exp(rng.uniform(np.log(cfg.erase_ratio[0]), np.log(cfg.erase_ratio[1])))
                h, w = min(1.0, np.sqrt(area * ratio)), min(1.0, np.sqrt(area / ratio))
                erase[i, f] = (rng.uniform(0, 1 - h), rng.uniform(0, 1 - w), h, w)
    return keep, erase


def apply_view(pixels: torch.Tensor, keep: np.ndarray, erase: np.ndarray) -> torch.Tensor:
    """One view of preprocessed frames ``(F, 3, S, S)``: masked frames and each frame's erased
    box (``erase (F, 4)``, or one box ``(4,)`` for every frame) set to zero (the normalised
    mean)."""
    x = pixels.clone()
    x[torch.as_tensor(~keep)] = 0.0
    boxes = np.broadcast_to(np.asarray(erase, float), (x.shape[0], 4))
    s = x.shape[-1]
    for f, box in enumerate(boxes):
        if box[0] >= 0:
            t, left, h, w = (int(round(v * s)) for v in box)
            x[f, :, t : t + max(1, h), left : left + max(1, w)] = 0.0
    return x


def _encode_tokens(tok: np.ndarray, dtype: str) -> np.ndarray:
    """Tokens as stored: float16/float32 as they are, bfloat16 as its uint16 bit patterns."""
    if dtype == "bfloat16":
        return (
            torch.from_numpy(np.ascontiguousarray(tok, np.float32))
            .to(torch.bfloat16)
            .view(torch.int16)
            .numpy()
            .view(np.uint16)
        )
    return tok.astype(dtype)


def _decode_tokens(raw: np.ndarray, dtype: str) -> torch.Tensor:
    """Stored tokens as float32 (bfloat16's bit patterns widened exactly)."""
    if dtype == "bfloat16":
        return torch.from_numpy(np.ascontiguousarray(raw).view(np.int16)).view(torch.bfloat16).float()
    return torch.from_numpy(np.asarray(raw, np.float32))


def build_feature_cache(
    path: str | Path,
    backbone: Any,
    ids: Sequence[str],
    pixels: Callable[[int], torch.Tensor],
    *,
    augment: AugmentConfig = AugmentConfig(),
    dtype: str = "float16",
    shard_size: int | None = None,
    device: str = "cpu",
    progress: bool = True,
) -> Path:
    """Run ``backbone`` once per view of every sample and store the tokens.

    ``pixels(i)`` returns sample ``i``'s preprocessed frames ``(F, 3, S, S)``; they go to
    ``device`` (and the backbone with them, where it has a ``to``). Stored per sample:
    ``tokens (V, n_tokens, D)`` in ``dtype`` (float16, bfloat16 or float32), ``frame_keep
    (V, F)``, ``erase (V, F, 4)``. ``shard_size``: ``path`` becomes a directory of files of that
    many samples each and an ``index.json`` (written last) naming them.
    """
    from trajmem import torch_runtime as rt

    if dtype not in TOKEN_DTYPES:
        raise ConfigError(f"dtype must be one of {TOKEN_DTYPES}, got {dtype!r}")
    path = Path(path)
    ids = [str(i) for i in ids]
    if len(set(ids)) != len(ids):
        raise ConfigError("sample ids of a feature cache must be unique")
    if shard_size is not None and (
        isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1
    ):
        raise ConfigError(f"shard_size must be a positive integer, got {shard_size!r}")
    dev = rt.resolve_device(device)
    if hasattr(backbone, "to"):
        backbone.to(dev)
    rng = np.random.default_rng(augment.seed)
    bar = tqdm(total=len(ids), desc="feature cache", disable=bar_disable(progress))

    def write_part(tmp: Path, rows: range) -> None:
        with h5py.File(tmp, "w") as f:
            tok_ds = keep_ds = erase_ds = None
            for j, i in enumerate(rows):
                px = pixels(i)
                keep, erase = view_masks(px.shape[0], augment, rng)
                views = torch.stack([apply_view(px, keep[v], erase[v]) for v in range(len(keep))]).to(dev)
                tok = backbone.tokens(views).float().cpu().numpy()
                if tok_ds is None:
                    v, n, d = tok.shape
                    stored = "uint16" if dtype == "bfloat16" else dtype
                    tok_ds = f.create_dataset(
                        "tokens", (len(rows), v, n, d), dtype=stored, chunks=(1, v, n, d)
                    )
                    keep_ds = f.create_dataset("frame_keep", (len(rows), v, px.shape[0]), dtype=bool)
                    erase_ds = f.create_dataset("erase", (len(rows), v, px.shape[0], 4), dtype="f8")
                tok_ds[j] = _encode_tokens(tok, dtype)
                keep_ds[j] = keep  # type: ignore[index]
                erase_ds[j] = erase  # type: ignore[index]
                bar.update(1)
            f.create_dataset("ids", data=np.array([ids[i] for i in rows], dtype=h5py.string_dtype()))
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            f.attrs["token_dtype"] = dtype
            f.attrs["backbone"] = json.dumps(backbone.identity, sort_keys=True)
            f.attrs["backbone_fingerprint"] = backbone.fingerprint
            f.attrs["augment"] = json.dumps(augment.__dict__)

    try:
        if shard_size is None:
            atomic.write_file(path, lambda tmp: write_part(tmp, range(len(ids))))
            return path
        path.mkdir(parents=True, exist_ok=True)
        names = []
        for k, start in enumerate(range(0, len(ids), shard_size)):
            name = f"shard-{k:05d}.h5"
            atomic.write_file(
                path / name,
                lambda tmp, s0=start: write_part(tmp, range(s0, min(len(ids), s0 + shard_size))),  # type: ignore[misc]
            )
            names.append(name)
        atomic.write_text(
            path / "index.json", json.dumps({"format": FORMAT, "version": VERSION, "shards": names})
        )
        return path
    finally:
        bar.close()


class _File:
    """One cache file, opened lazily in each process (h5py handles do not survive a fork)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._pid: int | None = None
        self._f: Any = None

    def handle(self) -> Any:
        if self._f is None or self._pid != os.getpid():
            self._f = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._f

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers get the path, not the handle
        return {"path": self.path, "_pid": None, "_f": None}


class FeatureCache:
    """Read access to a cache written by :func:`build_feature_cache`: a file, or a directory of
    shards with ``index.json``. Only the header and the ids are read on opening; :meth:`get`
    reads the rows a batch asks for."""

    def __init__(self, path: str | Path, *, backbone_fingerprint: str | None = None) -> None:
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"no feature cache at {str(path)!r}")
        if path.is_dir():
            index = path / "index.json"
            if not index.exists():
                raise ConfigError(f"{str(path)!r} is a directory without a feature-cache index.json")
            doc = json.loads(index.read_text())
            if doc.get("format") != FORMAT:
                raise ConfigError(f"{str(index)!r} is not a trajmem feature-cache index")
            files = [path / name for name in doc["shards"]]
        else:
            files = [path]
        self.path = path
        self._files: list[_File] = []
        self.ids, self._where = [], []
        meta = None
        for k, fpath in enumerate(files):
            with h5py.File(fpath, "r") as f:
                m = self._check(f, fpath, backbone_fingerprint)
                if meta is not None and (m["backbone_fingerprint"], m["shape"], m["dtype"]) != (
                    meta["backbone_fingerprint"],
                    meta["shape"],
                    meta["dtype"],
                ):
                    raise ConfigError(f"shard {str(fpath)!r} does not match the first shard of {str(path)!r}")
                meta = meta or m
                names = [s.decode() if isinstance(s, bytes) else str(s) for s in f["ids"][()]]
            self._files.append(_File(fpath))
            self.ids += names
            self._where += [(k, j) for j in range(len(names))]
        assert meta is not None
        self.backbone = meta["backbone"]
        self.backbone_fingerprint = meta["backbone_fingerprint"]
        self.token_dtype = meta["dtype"]
        self._version = meta["version"]
        self._shape = meta["shape"]  # (V, n_tokens, D)
        self._frames = meta["frames"]
        self._memory: tuple[np.ndarray, np.ndarray] | None = None
        self.pretrained = bool(self.backbone.get("pretrained", False))
        self._row = {s: i for i, s in enumerate(self.ids)}
        if len(self._row) != len(self.ids):
            raise ConfigError(f"{str(path)!r}: a sample id stands in more than one shard")

    @staticmethod
    def _check(f: Any, path: Path, backbone_fingerprint: str | None) -> dict[str, Any]:
        if f.attrs.get("format") != FORMAT:
            raise ConfigError(f"{str(path)!r} is not a trajmem feature cache")
        version = int(f.attrs["version"])
        if version not in READS:
            raise ConfigError(f"{str(path)!r}: feature cache version {version} is not one of {READS}")
        fp = str(f.attrs["backbone_fingerprint"])
        if backbone_fingerprint is not None and backbone_fingerprint != fp:
            raise FingerprintMismatchError(
                f"{str(path)!r} holds tokens of backbone {fp}, not {backbone_fingerprint}: rebuild the "
                "cache for this backbone"
            )
        dtype = str(f.attrs.get("token_dtype", f["tokens"].dtype))
        return {
            "backbone": json.loads(f.attrs["backbone"]),
            "backbone_fingerprint": fp,
            "dtype": dtype,
            "version": version,
            "shape": tuple(int(x) for x in f["tokens"].shape[1:]),
            "frames": int(f["frame_keep"].shape[-1]),
        }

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
        tok = np.asarray(tokens, np.float32)
        if tok.ndim != 4 or len(tok) != len(self.ids):
            raise ConfigError(f"tokens must be (N={len(self.ids)}, V, n, D), got {tok.shape}")
        n, v = tok.shape[:2]
        keep = np.ones((n, v, 4), bool) if frame_keep is None else np.asarray(frame_keep, bool)
        self._memory = (tok, keep)
        self._files, self._where = [], []
        self._shape, self._frames = tuple(tok.shape[1:]), keep.shape[-1]
        self.token_dtype, self._version = "float32", VERSION
        self.backbone, self.backbone_fingerprint = dict(backbone), backbone_fingerprint
        self.path = Path("<memory>")
        self.pretrained = bool(self.backbone.get("pretrained", False))
        self._row = {s: i for i, s in enumerate(self.ids)}
        return self

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def n_views(self) -> int:
        return self._shape[0]

    @property
    def n_tokens(self) -> int:
        return self._shape[1]

    @property
    def token_dim(self) -> int:
        return self._shape[2]

    def rows(self, ids: Sequence[str]) -> np.ndarray:
        try:
            return np.array([self._row[str(i)] for i in ids], dtype=np.int64)
        except KeyError as exc:
            raise ConfigError(
                f"sample {exc.args[0]!r} is not in the feature cache {str(self.path)!r}"
            ) from None

    def get(self, rows: np.ndarray, views: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(tokens (B, N, D) float32, frame_keep (B, F) bool)`` of view ``views[b]`` of row
        ``rows[b]``, read from the file(s) row by row (one chunk each)."""
        rows, views = np.asarray(rows, np.int64), np.asarray(views, np.int64)
        if rows.shape != views.shape or rows.ndim != 1:
            raise ConfigError(f"rows {rows.shape} and views {views.shape} must be one (B,) shape")
        if len(rows) and (rows.min() < 0 or rows.max() >= len(self.ids)):
            raise ConfigError(f"rows must be in 0..{len(self.ids) - 1}, got {rows.min()}..{rows.max()}")
        if len(views) and (views.min() < 0 or views.max() >= self.n_views):
            raise ConfigError(f"views must be in 0..{self.n_views - 1}, got {views.min()}..{views.max()}")
        if self._memory is not None:
            tok, keep = self._memory
            return torch.from_numpy(tok[rows, views]), torch.from_numpy(keep[rows, views])
        toks = torch.empty((len(rows), self.n_tokens, self.token_dim), dtype=torch.float32)
        keeps = np.empty((len(rows), self._frames), dtype=bool)
        for b, (r, v) in enumerate(zip(rows, views)):
            k, j = self._where[r]
            f = self._files[k].handle()
            toks[b] = _decode_tokens(f["tokens"][j, v], self.token_dtype)
            keeps[b] = f["frame_keep"][j, v]
        return toks, torch.from_numpy(keeps)

    def erase(self, row: int, view: int) -> np.ndarray:
        """The erased boxes ``(F, 4)`` of one view (−1: none; version-1 files: one box)."""
        if self._memory is not None:
            return np.full((self._frames, 4), -1.0)
        k, j = self._where[row]
        box = np.asarray(self._files[k].handle()["erase"][j, view])
        return np.broadcast_to(box, (self._frames, 4)).copy()


class FeatureDataset(torch.utils.data.Dataset):
    """``(tokens (n, D) float32, frame_keep (F,) bool)`` of ``(row, view)`` pairs of a cache:
    a ``Dataset`` for ``torch.utils.data.DataLoader`` (worker processes each open the files)."""

    def __init__(self, cache: FeatureCache, rows: Sequence[int], views: Sequence[int] | None = None) -> None:
        self.cache = cache
        self.rows = np.asarray(rows, np.int64)
        self.views = np.zeros(len(self.rows), np.int64) if views is None else np.asarray(views, np.int64)
        if self.views.shape != self.rows.shape:
            raise ConfigError(f"rows {self.rows.shape} and views {self.views.shape} differ")

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        tok, keep = self.cache.get(self.rows[i : i + 1], self.views[i : i + 1])
        return tok[0], keep[0]
