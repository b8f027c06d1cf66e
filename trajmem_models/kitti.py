"""Camera samples of a ``kitti_frames``-layout directory (docs/data.md): the 62 real KITTI
front-camera samples, or top-down renderings of recorded scenes (:mod:`trajmem_models.topdown`,
``trajmem-models render``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajmem.errors import ConfigError


@dataclass
class CameraSamples:
    """``frames (N, 4, H, W)`` uint8 grayscale or ``(N, 4, H, W, 3)`` RGB (oldest first, the
    last is the current frame),
    ``history (N, 4, 3)`` (t−1.5 … t), ``future (N, 8, 3)``, ``speed (N,)``, ``command (N,)``,
    ``sequence (N,)`` (for splitting), ``ids`` (``seq{1,2}_{frame:06d}``)."""

    frames: np.ndarray
    history: np.ndarray
    future: np.ndarray
    speed: np.ndarray
    command: np.ndarray
    sequence: np.ndarray
    ids: list[str]


def load_kitti_frames(directory: str | Path) -> CameraSamples:
    """Read ``index.npz`` and its frames (every frame cropped to the smallest size): grayscale,
    or RGB where the index says ``rgb`` (rendered frames)."""
    from PIL import Image

    d = Path(directory)
    if not (d / "index.npz").exists():
        raise ConfigError(f"no kitti_frames index at {str(d / 'index.npz')!r}")
    z = np.load(d / "index.npz", allow_pickle=False)
    files = z["frames"]
    mode = "RGB" if "rgb" in z.files and bool(z["rgb"]) else "L"
    cache: dict[str, np.ndarray] = {}
    for name in np.unique(files):
        if not (d / str(name)).exists():
            raise ConfigError(f"{str(d)!r}: index.npz names the frame {str(name)!r}, which is missing")
        with Image.open(d / str(name)) as im:
            cache[str(name)] = np.asarray(im.convert(mode))
    h = min(a.shape[0] for a in cache.values())
    w = min(a.shape[1] for a in cache.values())
    frames = np.stack([[cache[str(f)][:h, :w] for f in row] for row in files])
    past = z["past"].astype(np.float32)
    history = np.concatenate([past[:, 1:], np.zeros((len(past), 1, 3), np.float32)], axis=1)
    ids = [Path(str(s)).stem for s in z["image"]]  # the current frame names the sample
    return CameraSamples(
        frames=frames,
        history=history,
        future=z["future"].astype(np.float32),
        speed=z["speed"].astype(np.float32),
        command=z["command"].astype(np.int64),
        sequence=z["kitti_seq"],
        ids=ids,
    )
