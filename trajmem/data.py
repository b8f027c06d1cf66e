"""Loaders and splits of real driving logs (the windows schema of ``../shared/data``)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ._progress import bar_disable
from .errors import ConfigError, DataFileError, EmptyInputError, ShapeError
from .trajectory import HORIZON

_WINDOW_ARRAYS = ("past", "future", "speed", "source", "log", "t")


@dataclass(frozen=True)
class Windows:
    """Ego windows. ``future (N, 8, 3)``, ``history (N, 4, 3)`` at t−1.5, t−1.0, t−0.5, t (the
    last is the origin of the ego frame), ``speed (N,)`` m/s, ``source``/``log`` ``(N,)``
    strings, ``t (N,)`` seconds from the start of the log."""

    future: np.ndarray
    history: np.ndarray
    speed: np.ndarray
    source: np.ndarray
    log: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return len(self.future)

    def subset(self, index: np.ndarray) -> Windows:
        """Rows ``index`` (integer indices or a boolean mask) of every array."""
        return Windows(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @property
    def log_keys(self) -> np.ndarray:
        """``(N,)`` ``source/log`` strings: a log id that is unique across sources."""
        return np.char.add(np.char.add(self.source.astype(str), "/"), self.log.astype(str))

    def metadata(self) -> dict[str, np.ndarray]:
        """Metadata columns for a memory built from these windows."""
        return {"source": self.source, "log": self.log_keys, "t": self.t}


def load_windows(path: str | Path) -> Windows:
    """Load a windows file (``real_windows.npz`` schema; see ``../shared/data/README.md``).

    ``history`` is ``past[1:]`` plus the origin (docs/conventions.md); headings are unwrapped from 0 at
    t (the file wraps them to [-π, π)). Raises :class:`DataFileError`
    naming the file for a missing file, an unreadable one or missing arrays.
    """
    path = Path(path)
    if not path.exists():
        raise DataFileError(f"windows file {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _WINDOW_ARRAYS if k not in z.files]
            if missing:
                raise DataFileError(
                    f"{str(path)!r} is not a windows file: arrays {missing} are missing "
                    f"(it has {sorted(z.files)})"
                )
            arrays = {k: z[k] for k in _WINDOW_ARRAYS}
    except DataFileError:
        raise
    except Exception as exc:
        raise DataFileError(f"cannot read windows file {str(path)!r}: {exc}") from None
    past, future = arrays["past"], arrays["future"]
    n = len(future)
    if future.ndim != 3 or future.shape[1:] != (HORIZON, 3):
        raise ShapeError(f"{str(path)!r}: future must be (N, {HORIZON}, 3), got {future.shape}")
    if past.shape != (n, 4, 3):
        raise ShapeError(f"{str(path)!r}: past must be ({n}, 4, 3), got {past.shape}")
    for k in ("speed", "source", "log", "t"):
        if arrays[k].shape != (n,):
            raise ShapeError(f"{str(path)!r}: {k} must be ({n},), got {arrays[k].shape}")
    history = np.concatenate([past[:, 1:], np.zeros((n, 1, 3), past.dtype)], axis=1)
    # the file wraps yaw to [-pi, pi); the conventions' headings are unwrapped, continuous from 0 at t
    future = future.astype(np.float64)
    future[..., 2] = np.unwrap(np.concatenate([np.zeros((n, 1)), future[..., 2]], 1), axis=1)[:, 1:]
    history = history.astype(np.float64)
    history[..., 2] = np.unwrap(history[..., ::-1, 2], axis=1)[:, ::-1]
    return Windows(
        future=np.ascontiguousarray(future, dtype=np.float32),
        history=np.ascontiguousarray(history, dtype=np.float32),
        speed=arrays["speed"].astype(np.float32),
        source=arrays["source"].astype(str),
        log=arrays["log"].astype(str),
        t=arrays["t"].astype(np.float64),
    )


def split_by_log(
    logs: np.ndarray,
    *,
    test_fraction: float = 0.2,
    seed: int = 42,
    groups: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Split rows into train and test index arrays so that no log is in both.

    ``logs`` is ``(N,)`` log ids. With ``groups`` (e.g. the source of each row), logs are
    held out per group: each group with at least two logs gives ``round(test_fraction ·
    logs)`` of them (at least one) to the test part; a group with a single log stays in train.
    Without ``groups`` all logs are one group. Seeded; returns sorted ``int64`` indices.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ConfigError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
    logs = np.asarray(logs).astype(str)
    if logs.ndim != 1 or len(logs) == 0:
        raise ShapeError(f"logs must be a non-empty (N,) array, got shape {logs.shape}")
    groups = np.zeros(len(logs), dtype=int) if groups is None else np.asarray(groups)
    if groups.shape != logs.shape:
        raise ShapeError(f"groups must have the shape of logs {logs.shape}, got {groups.shape}")
    rng = np.random.default_rng(seed)
    test_logs: set[str] = set()
    for g in sorted(set(groups.tolist())):
        unique = sorted(set(logs[groups == g].tolist()))
        if len(unique) < 2:
            continue
        n_test = min(max(1, round(test_fraction * len(unique))), len(unique) - 1)
        test_logs.update(rng.choice(unique, size=n_test, replace=False).tolist())
    is_test = np.isin(logs, sorted(test_logs))
    return np.flatnonzero(~is_test), np.flatnonzero(is_test)


PAST_OFFSETS = (-2.0, -1.5, -1.0, -0.5)
FUTURE_OFFSETS = tuple(0.5 * i for i in range(1, 9))


def windows_from_log(
    timestamps: object,
    x: object,
    y: object,
    yaw: object,
    *,
    log: str = "log",
    source: str = "user",
    stride: float = 0.5,
    max_gap: float = 0.3,
) -> tuple[Windows, int]:
    """Cut ego-frame windows out of one world-frame ego log (how users bring their own logs).

    ``timestamps`` (s, strictly increasing), ``x``, ``y`` (m) and ``yaw`` (rad) are ``(M,)``.
    Poses are interpolated linearly on the timestamps (yaw unwrapped first) at t−2.0 … t−0.5
    (past), t and t+0.5 … t+4.0 (future), for t every ``stride`` seconds from 2 s after the
    first pose while the future lies inside the log, exactly as ``real_windows.npz`` was made.
    A window whose samples would bridge a hole of more than ``max_gap`` seconds between logged
    poses is skipped and counted. Returns ``(windows, skipped)``; the speed is
    ``|p(t+0.1) − p(t−0.1)| / 0.2``.
    """
    from ._validate import as_float_array

    arrays = [
        as_float_array(v, n, np.float64)
        for v, n in ((timestamps, "timestamps"), (x, "x"), (y, "y"), (yaw, "yaw"))
    ]
    ts, xs, ys, yaws = arrays
    for arr, name in zip(arrays, ("timestamps", "x", "y", "yaw")):
        if arr.ndim != 1 or arr.shape != ts.shape:
            raise ShapeError(f"{name} must be a 1-D array like timestamps {ts.shape}, got {arr.shape}")
        from ._validate import check_finite

        check_finite(arr, name)
    if len(ts) < 2:
        raise ShapeError(f"a log needs at least two poses, got {len(ts)}")
    steps = np.diff(ts)
    if (steps <= 0).any():
        i = int(np.flatnonzero(steps <= 0)[0])
        raise ConfigError(
            f"timestamps must increase strictly: timestamps[{i + 1}] = {ts[i + 1]!r} follows "
            f"timestamps[{i}] = {ts[i]!r}"
        )
    if not (stride > 0 and max_gap > 0):
        raise ConfigError(f"stride and max_gap must be positive, got {stride!r}, {max_gap!r}")
    yaw_u = np.unwrap(yaws)
    t_first, t_last = ts[0], ts[-1]
    centers = np.arange(t_first + 2.0, t_last - 4.0 + 1e-9, stride)
    offsets = np.array([*PAST_OFFSETS, 0.0, *FUTURE_OFFSETS, -0.1, 0.1])
    futures, pasts, speeds, times = [], [], [], []
    skipped = 0
    for t in centers:
        when = t + offsets
        hi = np.clip(np.searchsorted(ts, when, side="left"), 1, len(ts) - 1)
        exact = np.isclose(ts[np.minimum(hi, len(ts) - 1)], when, atol=1e-9, rtol=0)
        bridge = ts[hi] - ts[hi - 1]
        if ((bridge > max_gap) & ~exact).any():
            skipped += 1
            continue
        px, py, ph = (np.interp(when, ts, v) for v in (xs, ys, yaw_u))
        c, s = np.cos(ph[4]), np.sin(ph[4])
        dx, dy = px - px[4], py - py[4]
        ex, ey, eh = c * dx + s * dy, -s * dx + c * dy, ph - ph[4]
        pose = np.stack([ex, ey, eh], -1)
        pasts.append(pose[:4])
        futures.append(pose[5:13])
        speeds.append(np.hypot(px[14] - px[13], py[14] - py[13]) / 0.2)
        times.append(t - t_first)
    n = len(futures)
    past = np.array(pasts, np.float32).reshape(n, 4, 3)
    history = np.concatenate([past[:, 1:], np.zeros((n, 1, 3), np.float32)], axis=1)
    return (
        Windows(
            future=np.array(futures, np.float32).reshape(n, 8, 3),
            history=history,
            speed=np.array(speeds, np.float32),
            source=np.full(n, source),
            log=np.full(n, log),
            t=np.array(times, np.float64),
        ),
        skipped,
    )


def from_navsim_poses(poses: object, name: str = "poses") -> np.ndarray:
    """NAVSIM-style future poses ``(N, 8, 3)`` (x, y, heading in the rear-axle ego frame) as
    trajmem trajectories: validated, float32, headings unwrapped from 0 at t."""
    from .trajectory import as_trajectories

    traj = as_trajectories(poses, name, horizon=HORIZON).astype(np.float64)
    n = len(traj)
    traj[..., 2] = np.unwrap(np.concatenate([np.zeros((n, 1)), traj[..., 2]], 1), axis=1)[:, 1:]
    return traj.astype(np.float32)


def subsample_vocabulary(vocab: object, hz: float = 10.0, name: str = "vocabulary") -> np.ndarray:
    """A trajectory vocabulary recorded at ``hz`` (e.g. GTRS's ``(N, 40, 3)`` at 10 Hz, pose k at
    t + (k+1)/hz) subsampled to the 8 poses at 0.5 s: ``vocab[:, 4::5]`` at 10 Hz."""
    from ._validate import as_float_array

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


# -- data files (sniffed by content) -------------------------------------------------------
def trajectory_scenes(traj: np.ndarray, name: str) -> Windows:
    """Scenes of a bare trajectory set: no history or speed; each row its own log."""
    n = len(traj)
    return Windows(
        future=traj,
        history=np.zeros((n, 4, 3), np.float32),
        speed=np.zeros(n, np.float32),
        source=np.full(n, name),
        log=np.array([f"{name}/{i}" for i in range(n)]),
        t=np.zeros(n),
    )


def read_scenes(path: str | Path, split: str = "all", *, seed: int = 42, hz: float = 10.0) -> Windows:
    """The scenes of a data file, sniffed by content: a windows ``.npz`` (scenes with history;
    ``split`` "train"/"test" takes that part of the split by log, "all" everything), a
    trajectory set ``.npz`` (``trajectories`` and provenance columns) or trajectories ``.npy``
    (``(N, 8, 3)`` NAVSIM poses, or a vocabulary ``(N, 40, 3)`` at ``hz``). A bare trajectory
    set becomes scenes without history, each row its own log."""
    p = Path(path)
    if not p.exists():
        raise DataFileError(f"data file {path!r} does not exist")
    if p.suffix == ".npz" and is_trajectory_set(p):
        try:
            with np.load(p, allow_pickle=False) as z:
                traj = z["trajectories"]
        except Exception as exc:  # object arrays (pickles) are never read
            raise DataFileError(f"cannot read {path!r}: {exc}") from None
        return trajectory_scenes(from_navsim_poses(traj), p.stem)
    if p.suffix == ".npz":
        w = load_windows(p)
        if split == "all":
            return w
        tr, te = split_by_log(w.log_keys, groups=w.source, seed=seed)
        return w.subset(tr if split == "train" else te)
    if p.suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except Exception as exc:
            raise DataFileError(f"cannot read {path!r}: {exc}") from None
        traj = (
            from_navsim_poses(arr) if arr.ndim == 3 and arr.shape[1] == 8 else subsample_vocabulary(arr, hz)
        )
        return trajectory_scenes(traj, p.stem)
    raise DataFileError(f"{path!r}: expected a windows .npz or a trajectories .npy")


def is_trajectory_set(path: str | Path) -> bool:
    """Whether ``path`` is a trajectory set ``.npz`` (not a windows file)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return "trajectories" in z.files and "past" not in z.files
    except Exception:
        return False


def read_trajectories(path: str | Path, split: str = "all") -> np.ndarray:
    """Trajectories ``(N, T, 3)`` of a saved memory (``.h5``/``.hdf5``/``.zarr``), a trajectory
    set or a windows file (``split`` as in :func:`read_scenes`)."""
    if Path(path).suffix in (".h5", ".hdf5", ".zarr"):
        from .memory import TrajectoryMemory

        return np.asarray(TrajectoryMemory.load(path).trajectories)
    return read_scenes(path, split).future


def write_trajectory_set(out: str | Path, trajectories: np.ndarray, **provenance: np.ndarray) -> None:
    """Write a trajectory set ``.npz`` atomically: ``trajectories (N, T, 3)`` and provenance
    columns ``(N,)`` (source rows, counts, cluster sizes, ...)."""
    from .storage import atomic

    path = Path(out)
    if path.suffix != ".npz":
        raise ConfigError(f"the output must be an .npz trajectory set, got {out!r}")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, trajectories=trajectories, **provenance)  # type: ignore[arg-type]

    atomic.write_file(path, write)
