"""Top-down renderings of a :class:`~trajmem_models.labels.Scene`, one image per 10 Hz frame,
so the image path (a video backbone, the feature cache, the intent predictor) has something
to see on scenes recorded as boxes and map polygons — highway-env's simulated scenes, the
nuScenes / ScenarioNet / AV2 scenes.

Each frame is drawn in the rear-axle ego frame of its own time, as a camera mounted on the car
would see it: heading up, the ego ``ego_row`` of the way down the image, ``meters`` across.
Layers, back to front: the drivable area (lane polygons, else the road boundaries) dark grey,
lane centre lines mid grey, road boundaries light grey, other road users as oriented boxes
(vehicles blue, pedestrians orange, cyclists yellow, static objects red), the ego green.
Images are ``(size, size, 3)`` uint8 RGB; the same scene and time give the same pixels.

:func:`camera_samples` turns every ``stride``-th eligible time of some scenes into the samples
of the image path (4 frames at t−1.5, −1.0, −0.5, 0 s, history, future, speed, command), and
:func:`write_camera_samples` writes them as a camera-samples directory (PNG frames + an
``index.npz``, the ``kitti_frames`` layout), which ``trajmem-models features --frames`` and
``train-intent --frames`` read (``trajmem-models render``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from trajmem.errors import ConfigError
from trajmem.storage import atomic
from trajmem.util import bar_disable

from .kitti import CameraSamples
from .labels.job import command_of
from .scene.scene import HZ, Scene

#: Frame offsets of a sample (10 Hz steps before now): t−1.5, −1.0, −0.5, 0 s.
FRAME_OFFSETS = (15, 10, 5, 0)

BACKGROUND = (0, 0, 0)
DRIVABLE = (64, 64, 64)
LANE_LINE = (120, 120, 120)
BOUNDARY = (200, 200, 200)
EGO = (0, 220, 90)
AGENT_COLORS = {
    "VEHICLE": (60, 120, 255),
    "PEDESTRIAN": (255, 150, 40),
    "CYCLIST": (250, 230, 40),
    "TRAFFIC_CONE": (230, 40, 40),
    "TRAFFIC_BARRIER": (230, 40, 40),
}


@dataclass(frozen=True)
class TopDownConfig:
    """``size`` pixels square, ``meters`` across (so ``meters / size`` m per pixel), the ego
    ``ego_row`` of the way down (0.5: centred; 0.75: three quarters of the view ahead)."""

    size: int = 128
    meters: float = 64.0
    ego_row: float = 0.75

    def __post_init__(self) -> None:
        if isinstance(self.size, bool) or not isinstance(self.size, int) or not 8 <= self.size <= 4096:
            raise ConfigError(f"size must be an integer number of pixels in 8..4096, got {self.size!r}")
        if not (isinstance(self.meters, (int, float)) and np.isfinite(self.meters) and self.meters > 0):
            raise ConfigError(f"meters must be a positive finite width of the view, got {self.meters!r}")
        if not (isinstance(self.ego_row, (int, float)) and 0.0 <= self.ego_row <= 1.0):
            raise ConfigError(f"ego_row must be a fraction of the height in [0, 1], got {self.ego_row!r}")


def _pixels(scene: Scene, t: int, xy: np.ndarray, cfg: TopDownConfig) -> np.ndarray:
    """World ``(P, 2)`` → pixel ``(P, 2)`` (column, row) in the ego view of time ``t``."""
    local = scene.to_ego(t, xy)
    per_m = cfg.size / cfg.meters
    col = cfg.size / 2.0 - local[:, 1] * per_m
    row = cfg.size * cfg.ego_row - local[:, 0] * per_m
    return np.stack([col, row], axis=1)


def _box(state: np.ndarray) -> np.ndarray:
    """The 4 world corners ``(4, 2)`` of ``[x, y, heading, vx, vy, length, width]``."""
    x, y, h, _, _, length, width = state
    c, s = np.cos(h), np.sin(h)
    dx = np.array([1, 1, -1, -1]) * length / 2
    dy = np.array([1, -1, -1, 1]) * width / 2
    return np.stack([x + c * dx - s * dy, y + s * dx + c * dy], axis=1)


def _visible(px: np.ndarray, size: int) -> bool:
    return bool((px.max(0) >= 0).all() and (px.min(0) < size).all())


def render_topdown(scene: Scene, t: int, cfg: TopDownConfig = TopDownConfig()) -> np.ndarray:
    """The top-down image ``(size, size, 3)`` uint8 of ``scene`` at time index ``t`` (module
    docstring: frame, layers, colours)."""
    from PIL import Image, ImageDraw

    if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= int(t) < scene.n_steps:
        raise ConfigError(f"scene {scene.name!r}: time index must be in 0..{scene.n_steps - 1}, got {t!r}")
    t = int(t)
    if not np.isfinite(scene.ego[t, :3]).all():
        raise ConfigError(f"scene {scene.name!r}: the ego is not observed at time index {t}")
    im = Image.new("RGB", (cfg.size, cfg.size), BACKGROUND)
    draw = ImageDraw.Draw(im)
    line = max(1, round(cfg.size / 128))

    def polyline(points: np.ndarray, fill: tuple[int, int, int], *, closed: bool = False) -> None:
        if len(points) < 2:
            return
        px = _pixels(scene, t, points[:, :2], cfg)
        if _visible(px, cfg.size):
            pts = [tuple(p) for p in px] + ([tuple(px[0])] if closed else [])
            draw.line(pts, fill=fill, width=line)

    areas = [p for p in scene.lane_polygons if len(p) >= 3] or [b for b in scene.boundaries if len(b) >= 3]
    for poly in areas:
        px = _pixels(scene, t, poly[:, :2], cfg)
        if _visible(px, cfg.size):
            draw.polygon([tuple(p) for p in px], fill=DRIVABLE)
    for lane in scene.lanes:
        polyline(lane, LANE_LINE)
    for ring in scene.boundaries:
        polyline(ring, BOUNDARY, closed=True)
    for state, kind in zip(scene.agents[:, t], scene.agent_type):
        if np.isfinite(state).all():
            px = _pixels(scene, t, _box(state), cfg)
            if _visible(px, cfg.size):
                colour = AGENT_COLORS.get(str(kind), AGENT_COLORS["VEHICLE"])
                draw.polygon([tuple(p) for p in px], fill=colour)
    draw.polygon([tuple(p) for p in _pixels(scene, t, _box(scene.ego[t]), cfg)], fill=EGO)
    return np.asarray(im, dtype=np.uint8)


def camera_samples(
    scenes: Sequence[Scene],
    *,
    stride: int = 1,
    cfg: TopDownConfig = TopDownConfig(),
    progress: bool = True,
) -> tuple[CameraSamples, np.ndarray, list[tuple[str, int]]]:
    """Every ``stride``-th eligible time of ``scenes`` as image-path samples.

    Returns ``(samples, images, keys)``: ``samples.frames (N, 4, size, size, 3)`` uint8 (t−1.5
    … t, each in its own ego frame), ``history (N, 4, 3)``, ``future (N, 8, 3)``, ``speed (N,)``
    m/s, ``command (N,)`` (from the future, as the scene labels: 0 left, 1 straight, 2 right),
    ``sequence (N,)`` (the scene's split from ``meta["split"]`` or highway-env's seed split,
    else ``"all"``), ``ids`` ``<scene>_t<index>``; ``images (M, size, size, 3)`` the distinct
    frames, and ``keys`` their ``(scene name, time index)``."""
    samples, images, keys, _ = _render(_plan(scenes, stride), cfg, progress)
    return samples, images, keys


def _plan(scenes: Sequence[Scene], stride: int) -> list[tuple[Scene, int]]:
    """``(scene, time index)`` of every ``stride``-th eligible time."""
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"stride must be a positive integer, got {stride!r}")
    if not scenes:
        raise ConfigError("no scenes to render")
    plan = [(sc, int(t)) for sc in scenes for t in sc.eligible_times()[::stride]]
    if not plan:
        raise ConfigError("the scenes have no eligible time (2 s of history and 4 s of future)")
    return plan


def _render(
    plan: list[tuple[Scene, int]], cfg: TopDownConfig, progress: bool
) -> tuple[CameraSamples, np.ndarray, list[tuple[str, int]], np.ndarray]:
    """:func:`camera_samples` of ``plan``, and ``(N, 4)`` each sample's rows of the images."""
    frame_of: dict[tuple[str, int], int] = {}
    images: list[np.ndarray] = []
    bar = tqdm(total=len(plan), desc="render", unit="sample", disable=bar_disable(progress))
    hist, fut, speed, cmd, seq, ids, index = [], [], [], [], [], [], []
    for sc, t in plan:
        row = []
        for off in FRAME_OFFSETS:
            key = (sc.name, t - off)
            if key not in frame_of:
                frame_of[key] = len(images)
                images.append(render_topdown(sc, t - off, cfg))
            row.append(frame_of[key])
        h, f, v = sc.window(t)
        hist.append(h)
        fut.append(f)
        speed.append(v)
        cmd.append(command_of(f))
        seq.append(_split(sc))
        ids.append(f"{sc.name}_t{t:04d}")
        index.append(row)
        bar.update()
    bar.close()
    stack, rows = np.stack(images), np.array(index)
    samples = CameraSamples(
        frames=stack[rows],
        history=np.stack(hist).astype(np.float32),
        future=np.stack(fut).astype(np.float32),
        speed=np.array(speed, np.float32),
        command=np.array(cmd, np.int64),
        sequence=np.array(seq),
        ids=ids,
    )
    return samples, stack, list(frame_of), rows


def _split(scene: Scene) -> str:
    meta = scene.meta or {}
    if "split" in meta:
        return str(meta["split"])
    if meta.get("source") == "highway-env" and "seed" in meta:
        from .sim.highway import split_of

        return split_of(int(meta["seed"]))
    return "all"


def write_camera_samples(
    scenes: Sequence[Scene],
    directory: str | Path,
    *,
    stride: int = 1,
    cfg: TopDownConfig = TopDownConfig(),
    progress: bool = True,
) -> CameraSamples:
    """Render :func:`camera_samples` of ``scenes`` and write them as a camera-samples directory:
    one PNG per distinct frame (``<scene>_t<index>.png``) and ``index.npz`` in the layout of
    ``kitti_frames`` (``image``, ``frames``, ``frame_index``, ``frame_dt``, ``past`` at t−2.0 …
    t−0.5, ``future``, ``speed``, ``command``, ``kitti_seq`` = the split, ``seq``, ``frame``,
    ``t``) plus ``rgb = True`` and the renderer's settings. Each file is written atomically;
    ``index.npz`` last, so a directory without it is not a finished one."""
    from PIL import Image

    plan = _plan(scenes, stride)
    samples, images, keys, rows = _render(plan, cfg, progress)
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    names = np.array([f"{name}_t{t:04d}.png" for name, t in keys])  # a sample's id: its current frame's name
    for img, name in zip(images, names):
        atomic.write_file(d / str(name), lambda p, img=img: Image.fromarray(img).save(p, format="PNG"))  # type: ignore[misc]
    frames = names[rows]
    times = np.array([t for _, t in plan], np.int64)
    index = {
        "image": frames[:, -1],
        "frames": frames,
        "frame_index": times[:, None] - np.array(FRAME_OFFSETS, np.int64),
        "frame_dt": np.tile(-np.array(FRAME_OFFSETS, np.float64) / HZ, (len(plan), 1)),
        "past": np.stack([_past(sc, t) for sc, t in plan]).astype(np.float32),
        "future": samples.future,
        "speed": samples.speed,
        "command": samples.command,
        "kitti_seq": samples.sequence.astype(str),
        "seq": np.unique(samples.sequence.astype(str), return_inverse=True)[1].astype(np.int64),
        "frame": times,
        "t": np.array([float(sc.ts[t]) for sc, t in plan]),
        "rgb": np.array(True),
        "renderer": np.array(json.dumps({"size": cfg.size, "meters": cfg.meters, "ego_row": cfg.ego_row})),
    }

    def write_index(tmp: Path) -> None:
        with open(tmp, "wb") as fh:  # a file object: np.savez adds no ".npz" to the temporary name
            np.savez(fh, **index)

    atomic.write_file(d / "index.npz", write_index)
    return samples


def _past(scene: Scene, t: int) -> np.ndarray:
    """The ego's rear-axle poses at t−2.0, −1.5, −1.0, −0.5 s in the ego frame of ``t``."""
    idx = t - np.array([20, 15, 10, 5])
    xy = scene.to_ego(t, scene.rear_axle[idx, :2])
    head = np.unwrap(scene.ego[idx, 2] - scene.rear_axle[t, 2])
    return np.concatenate([xy, head[:, None]], axis=1)
