"""NAVSIM ``Scene`` objects (the real dataclasses of ``navsim.common.dataclasses``) built from
data trajmem has: a trajmem :class:`~trajmem_models.labels.Scene` (agents and map at 10 Hz) or
ego windows with camera frames (the KITTI samples).

NAVSIM's scenes are 2 Hz frames: ``num_history_frames`` (4: t−1.5 … t) then
``num_future_frames`` (8: t+0.5 … t+4.0); ego poses are global rear-axle poses, velocity and
acceleration in the ego frame, the driving command NAVSIM's one-hot of 4 (left, straight, right,
unknown), annotations in the ego frame of each frame (``x, y, z, length, width, height,
heading``). Only ``cam_f0`` carries an image. ``map_api`` is ``None``: these scenes have no
nuPlan map (NAVSIM's scorer gets its map from :class:`~trajmem_models.labels.NavsimScorer`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from trajmem.errors import ConfigError, ShapeError

from ..labels.job import command_of
from ..scene.scene import Scene

CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
_NAMES = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "bicycle"}


def _dc():
    try:
        from navsim.common import dataclasses as dc
    except ImportError as exc:
        raise ConfigError(f"building NAVSIM scenes needs NAVSIM importable ({exc})") from None
    return dc


def one_hot_command(command: int) -> np.ndarray:
    """NAVSIM's driving command: one-hot of 4 (left, straight, right, unknown)."""
    if not 0 <= int(command) <= 3:
        raise ConfigError(f"a driving command is 0..3 (left, straight, right, unknown), got {command!r}")
    out = np.zeros(4, np.int64)
    out[int(command)] = 1
    return out


def _rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ShapeError(f"a camera image must be (H, W) or (H, W, 3), got {img.shape}")
    return np.ascontiguousarray(img.astype(np.uint8))


def make_scene(
    *,
    poses: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    command: int,
    images: Sequence[np.ndarray] | None = None,
    boxes: Sequence[tuple[np.ndarray, list[str], list[str]]] | None = None,
    log_name: str,
    token: str,
    map_name: str = "",
    timestamps_us: np.ndarray | None = None,
    num_history_frames: int = 4,
) -> Any:
    """A NAVSIM ``Scene`` of ``F`` frames at 2 Hz.

    ``poses (F, 3)`` global rear-axle ``x, y, heading``; ``velocity``, ``acceleration (F, 2)``
    ego frame; ``command`` of the current frame (the last history frame); ``images``: the
    ``cam_f0`` image of each history frame (``(H, W)`` or ``(H, W, 3)`` uint8); ``boxes``: per
    frame ``(boxes (M, 7) ego frame, names, track tokens)``."""
    dc = _dc()
    poses = np.asarray(poses, np.float64)
    f = len(poses)
    if poses.shape != (f, 3) or f <= num_history_frames:
        raise ShapeError(f"poses must be (F, 3) with F > {num_history_frames}, got {poses.shape}")
    if images is not None and len(images) != num_history_frames:
        raise ShapeError(f"{len(images)} images for {num_history_frames} history frames")
    ts = np.arange(f) * 500_000 if timestamps_us is None else np.asarray(timestamps_us, np.int64)
    cmd = one_hot_command(command)
    frames = []
    for i in range(f):
        cams = {c: dc.Camera() for c in CAMERAS}
        if images is not None and i < num_history_frames:
            cams["cam_f0"] = dc.Camera(image=_rgb(images[i]))
        b, names, tracks = boxes[i] if boxes is not None else (np.zeros((0, 7)), [], [])
        frames.append(
            dc.Frame(
                token=f"{token}_{i}",
                timestamp=int(ts[i]),
                roadblock_ids=[],
                traffic_lights=[],
                annotations=dc.Annotations(
                    boxes=np.asarray(b, np.float32).reshape(-1, 7),
                    names=list(names),
                    velocity_3d=np.zeros((len(names), 3), np.float32),
                    instance_tokens=list(tracks),
                    track_tokens=list(tracks),
                ),
                ego_status=dc.EgoStatus(
                    ego_pose=poses[i],
                    ego_velocity=np.asarray(velocity[i], np.float32),
                    ego_acceleration=np.asarray(acceleration[i], np.float32),
                    driving_command=cmd,
                    in_global_frame=True,
                ),
                lidar=dc.Lidar(),
                cameras=dc.Cameras(**cams),
            )
        )
    meta = dc.SceneMetadata(
        log_name=log_name,
        scene_token=token,
        map_name=map_name,
        initial_token=f"{token}_0",
        num_history_frames=num_history_frames,
        num_future_frames=f - num_history_frames,
    )
    return dc.Scene(scene_metadata=meta, map_api=None, frames=frames)


def navsim_scene(scene: Scene, t: int, *, images: Sequence[np.ndarray] | None = None) -> Any:
    """The NAVSIM ``Scene`` of scene time ``t`` of a trajmem scene: frames at t−1.5 … t+4.0 (2 Hz),
    the logged ego at the rear axle, the agents within the scorer's radius as annotations, the
    command from the logged future (y at 4 s beyond ±2 m: left / right, else straight)."""
    t = int(t)
    idx = t + 5 * np.arange(-3, 9)
    if idx[0] < 0 or idx[-1] >= scene.n_steps:
        raise ConfigError(f"time {t} of scene {scene.name!r} has no 1.5 s of history and 4 s of future")
    st = scene.ego_states[idx]
    near = scene.near_agents(t)
    boxes = []
    for i in idx:
        x0, y0, h0 = scene.rear_axle[i]
        ag = scene.agents[near, i]
        ok = np.isfinite(ag[:, 0]) & np.isin(scene.agent_type[near], list(_NAMES) + ["TRAFFIC_CONE"])
        d = ag[ok, :2] - (x0, y0)
        c, s = np.cos(h0), np.sin(h0)
        b = np.zeros((int(ok.sum()), 7), np.float32)
        b[:, 0], b[:, 1] = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        b[:, 3], b[:, 4], b[:, 5] = ag[ok, 5], ag[ok, 6], 1.5
        b[:, 6] = np.angle(np.exp(1j * (ag[ok, 2] - h0)))
        names = [_NAMES.get(str(k), "traffic_cone") for k in scene.agent_type[near][ok]]
        boxes.append((b, names, [f"track_{a}" for a in near[ok]]))
    return make_scene(
        poses=st[:, :3],
        velocity=st[:, 3:5],
        acceleration=st[:, 5:7],
        command=command_of(scene.window(t)[1]),
        images=images,
        boxes=boxes,
        log_name=scene.name,
        token=f"{scene.name}_{t}",
        map_name=scene.map_name,
        timestamps_us=np.round(scene.ts[idx] * 1e6).astype(np.int64),
    )


def window_scene(
    history: np.ndarray,
    future: np.ndarray,
    speed: float,
    command: int,
    *,
    images: Sequence[np.ndarray] | None = None,
    log_name: str,
    token: str,
) -> Any:
    """A NAVSIM ``Scene`` from an ego window (``history (4, 3)`` t−1.5 … t, ``future (8, 3)``, the
    ego frame of t as the global frame) and the camera frames of the history: the KITTI samples.
    Velocities are finite differences of the poses (the current one ``speed`` along x)."""
    poses = np.concatenate([np.asarray(history, np.float64), np.asarray(future, np.float64)])
    if poses.shape != (12, 3):
        raise ShapeError(
            f"history (4, 3) and future (8, 3) expected, got {np.shape(history)}, {np.shape(future)}"
        )
    v = np.zeros((12, 2))
    step = np.gradient(poses[:, :2], 0.5, axis=0)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    v[:, 0] = c * step[:, 0] + s * step[:, 1]
    v[:, 1] = -s * step[:, 0] + c * step[:, 1]
    v[3] = (float(speed), 0.0)
    a = np.zeros((12, 2))
    a[:, 0] = np.gradient(v[:, 0], 0.5)
    return make_scene(
        poses=poses,
        velocity=v,
        acceleration=a,
        command=command,
        images=images,
        log_name=log_name,
        token=token,
    )
