"""NAVSIM's trajectories, vocabularies and scenes as trajmem data."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from .._progress import bar_disable
from ..errors import ConfigError, DataFileError, EmptyInputError, ShapeError
from ..trajectory import HORIZON
from .windows import Windows


def from_navsim_poses(poses: object, name: str = "poses") -> np.ndarray:
    """NAVSIM-style future poses ``(N, 8, 3)`` (x, y, heading in the rear-axle ego frame) as
    trajmem trajectories: validated, float32, headings unwrapped from 0 at t."""
    from ..trajectory import as_trajectories

    traj = as_trajectories(poses, name, horizon=HORIZON).astype(np.float64)
    n = len(traj)
    traj[..., 2] = np.unwrap(np.concatenate([np.zeros((n, 1)), traj[..., 2]], 1), axis=1)[:, 1:]
    return traj.astype(np.float32)


def subsample_vocabulary(vocab: object, hz: float = 10.0, name: str = "vocabulary") -> np.ndarray:
    """A trajectory vocabulary recorded at ``hz`` (e.g. GTRS's ``(N, 40, 3)`` at 10 Hz, pose k at
    t + (k+1)/hz) subsampled to the 8 poses at 0.5 s: ``vocab[:, 4::5]`` at 10 Hz."""
    from .._validate import as_float_array

    arr = as_float_array(vocab, name, np.float32)
    step = 0.5 * hz
    if arr.ndim != 3 or arr.shape[2] not in (2, 3) or abs(step - round(step)) > 1e-9 or step < 1:
        raise ShapeError(
            f"{name} must be (N, T, 3) sampled at a multiple of 2 Hz, got {arr.shape} at {hz} Hz"
        )
    step = int(round(step))
    if arr.shape[1] != HORIZON * step:
        raise ShapeError(f"{name} at {hz:g} Hz must have {HORIZON * step} poses (4 s), got shape {arr.shape}")
    return from_navsim_poses(arr[:, step - 1 :: step], name)


EVALUATION_SPLITS = ("navtest", "navhard", "test", "private_test", "warmup")


def from_navsim_scene_list(scenes: Iterable[Any], *, split: str, progress: bool = False) -> Windows:
    """Ego windows of NAVSIM ``Scene`` objects (``navsim.common.dataclasses.Scene``, duck-typed:
    no NAVSIM import here): ``future`` from ``get_future_trajectory(8)`` and ``history`` from
    ``get_history_trajectory(4)`` (rear-axle frame of the current frame), speed from the current
    ego velocity, ``source = "navsim/<split>"``, ``log`` the scene's log name (for
    ``exclude={"log": ...}``), ``t`` the current frame's timestamp in seconds.

    ``split`` names where the scenes come from and must not be an evaluation split
    (:data:`EVALUATION_SPLITS`): a memory holding the trajectories it is evaluated on measures
    recall, not planning."""
    from tqdm.auto import tqdm

    if not isinstance(split, str) or not split:
        raise ConfigError(f"split must name the NAVSIM split the scenes come from, got {split!r}")
    if split.lower() in EVALUATION_SPLITS:
        raise ConfigError(
            f"split {split!r} is an evaluation split: build memories from navtrain (or another training "
            "split), never from the scenes you evaluate on"
        )
    fut, hist, speed, log, ts = [], [], [], [], []
    for scene in tqdm(scenes, desc="navsim scenes", unit="scene", disable=bar_disable(progress)):
        try:
            meta = scene.scene_metadata
            f = np.asarray(scene.get_future_trajectory(HORIZON).poses, np.float64)
            h = np.asarray(scene.get_history_trajectory(4).poses, np.float64)
            now = scene.frames[meta.num_history_frames - 1]
        except (AttributeError, IndexError, AssertionError) as exc:
            raise DataFileError(f"not a NAVSIM scene with 4 history and 8 future frames ({exc})") from None
        fut.append(f)
        hist.append(h)
        speed.append(float(np.hypot(*np.asarray(now.ego_status.ego_velocity, np.float64)[:2])))
        log.append(str(meta.log_name))
        ts.append(float(now.timestamp) * 1e-6)
    if not fut:
        raise EmptyInputError("no NAVSIM scenes were given")
    return Windows(
        future=from_navsim_poses(np.stack(fut), "NAVSIM future trajectories"),
        history=np.stack(hist).astype(np.float32),
        speed=np.array(speed, np.float32),
        source=np.full(len(fut), f"navsim/{split}"),
        log=np.array(log),
        t=np.array(ts, np.float64),
    )


def from_navsim_scenes(scene_loader: Any, *, split: str = "navtrain", progress: bool = True) -> Windows:
    """Ego windows of every scene of a NAVSIM ``SceneLoader`` (``tokens`` and
    ``get_scene_from_token``), e.g. the navtrain split for a trajectory memory::

        loader = SceneLoader(data_path=.../navsim_logs/trainval, original_sensor_path=...,
                             scene_filter=navtrain_filter)  # NAVSIM's own loader and filter
        w = trajmem.data.from_navsim_scenes(loader, split="navtrain")
        mem = trajmem.TrajectoryMemory.build(w.future, encoder, metadata=w.metadata())

    See :func:`from_navsim_scene_list` for the fields and the refusal of evaluation splits."""
    tokens = list(getattr(scene_loader, "tokens", None) or [])
    if not hasattr(scene_loader, "get_scene_from_token"):
        raise ConfigError(f"a NAVSIM SceneLoader is needed, got {type(scene_loader).__name__}")
    if not tokens:
        raise EmptyInputError("the scene loader holds no scenes")
    return from_navsim_scene_list(
        (scene_loader.get_scene_from_token(t) for t in tokens), split=split, progress=progress
    )
