"""Data files sniffed by content: windows, trajectory sets, vocabularies and saved memories."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataFileError
from .navsim import from_navsim_poses, subsample_vocabulary
from .windows import Windows, load_windows, split_by_log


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
        has_history=False,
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
        if arr.ndim == 3 and arr.shape[1] == 8:
            traj = from_navsim_poses(arr, f"{path!r}")
        elif arr.ndim == 3 and arr.shape[1] > 8 and abs(arr.shape[1] / 8 - 0.5 * hz) < 1e-9:
            traj = subsample_vocabulary(arr, hz, f"{path!r}")
        else:
            raise DataFileError(
                f"{path!r} holds an array of shape {arr.shape}: a trajectories .npy is (N, 8, 3) poses "
                f"at 0.5 s, or a vocabulary (N, {int(round(4 * hz))}, 3) at --hz {hz:g}"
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
        from ..memory import TrajectoryMemory

        return np.asarray(TrajectoryMemory.load(path).trajectories)
    return read_scenes(path, split).future


def write_trajectory_set(out: str | Path, trajectories: np.ndarray, **provenance: np.ndarray) -> None:
    """Write a trajectory set ``.npz`` atomically: ``trajectories (N, T, 3)`` and provenance
    columns ``(N,)`` (source rows, counts, cluster sizes, ...)."""
    from ..storage import atomic

    path = Path(out)
    if path.suffix != ".npz":
        raise ConfigError(f"the output must be an .npz trajectory set, got {out!r}")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, trajectories=trajectories, **provenance)  # type: ignore[arg-type]

    atomic.write_file(path, write)
