"""Loaders and splits of real driving logs (the windows schema of ``../shared/data``)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .errors import ConfigError, DataFileError, ShapeError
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

    ``history`` is ``past[1:]`` plus the origin (DESIGN.md). Raises :class:`DataFileError`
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
