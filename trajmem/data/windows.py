"""Ego windows (the ``real_windows.npz`` schema, docs/conventions.md): loading, splitting by log
and cutting them out of a world-frame log."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataFileError, MetadataError, ShapeError
from ..trajectory import HORIZON

_WINDOW_ARRAYS = ("past", "future", "speed", "source", "log", "t")


@dataclass(frozen=True, repr=False)
class Windows:
    """Ego windows. ``future (N, 8, 3)``, ``history (N, 4, 3)`` at t−1.5, t−1.0, t−0.5, t (the
    last is the origin of the ego frame), ``speed (N,)`` m/s, ``source``/``log`` ``(N,)``
    strings, ``t (N,)`` seconds from the start of the log; ``track (N,)`` strings (``"ego"`` or
    an agent id) where the windows come from several tracks of a scene, else ``None``;
    ``past (N, 4, 3)`` at t−2.0 … t−0.5 where the source has the pose at t−2.0 (the
    ``real_windows.npz`` schema), else ``None``. ``has_history`` is ``False`` for scenes made
    from bare trajectories (no history, no speed: ``history`` and ``speed`` are zeros there and
    producers that extrapolate the history refuse them).

    ``log`` is the one identity of a log: the value :meth:`metadata` writes into a memory's
    ``log`` column and the value ``exclude={"log": windows.log}`` takes.

    What the baseline producers (:mod:`trajmem.producers`) take as the scene of a query."""

    future: np.ndarray
    history: np.ndarray
    speed: np.ndarray
    source: np.ndarray
    log: np.ndarray
    t: np.ndarray
    track: np.ndarray | None = None
    past: np.ndarray | None = None
    has_history: bool = True

    def __len__(self) -> int:
        return len(self.future)

    def __repr__(self) -> str:
        logs = len(set(np.asarray(self.log).tolist()))
        sources = sorted(set(np.asarray(self.source).tolist()))
        shown = ", ".join(sources[:3]) + (f", … ({len(sources)} sources)" if len(sources) > 3 else "")
        extra = "" if self.has_history else ", no history"
        tracks = "" if self.track is None else f", {len(set(self.track.tolist()))} tracks"
        return f"Windows({len(self):,} windows, {logs:,} logs, sources: {shown or '-'}{tracks}{extra})"

    def subset(self, index: np.ndarray) -> Windows:
        """Rows ``index`` (integer indices or a boolean mask) of every array."""
        return replace(
            self,
            future=self.future[index],
            history=self.history[index],
            speed=self.speed[index],
            source=self.source[index],
            log=self.log[index],
            t=self.t[index],
            track=None if self.track is None else self.track[index],
            past=None if self.past is None else self.past[index],
        )

    def with_track(self, track: str) -> Windows:
        """These windows with ``track`` set to ``track`` on every row."""
        return replace(self, track=np.full(len(self), track))

    @property
    def log_keys(self) -> np.ndarray:
        """``(N,)`` ``source/log`` strings. Kept for code that split by it; ``log`` is the
        identity a memory's ``log`` column holds and ``exclude`` takes."""
        return np.char.add(np.char.add(self.source.astype(str), "/"), self.log.astype(str))

    def metadata(self) -> dict[str, np.ndarray]:
        """Metadata columns for a memory built from these windows: ``source``, ``log`` (exactly
        :attr:`log`, so ``exclude={"log": windows.log}`` matches it), ``t`` and ``track`` where
        known. A log name used by two sources is refused (:class:`MetadataError`): an exclusion
        by it would remove the other source's log too."""
        log, source = self.log.astype(str), self.source.astype(str)
        if len(log):
            pairs = np.unique(np.stack([log, source], 1), axis=0)
            names, counts = np.unique(pairs[:, 0], return_counts=True)
            if (counts > 1).any():
                name = str(names[counts > 1][0])
                both = sorted(pairs[pairs[:, 0] == name, 1].tolist())
                raise MetadataError(
                    f"log {name!r} occurs in sources {both}: one log identity must name one log; "
                    "rename the logs (for example windows.qualified(), log = 'source/log')"
                )
        cols = {"source": source, "log": log, "t": self.t}
        if self.track is not None:
            cols["track"] = self.track
        return cols

    def qualified(self) -> Windows:
        """These windows with ``log`` = ``source/log`` (unique across sources)."""
        return replace(self, log=self.log_keys)


def load_windows(path: str | Path) -> Windows:
    """Load a windows file (``real_windows.npz`` schema; docs/data.md and docs/conventions.md),
    as :func:`save_windows` writes it too.

    The file holds ``future``, ``speed``, ``source``, ``log``, ``t`` and ``past`` (t−2.0 …
    t−0.5) and/or ``history`` (t−1.5 … t); optionally ``track``. Without ``history`` it is
    ``past[1:]`` plus the origin (docs/conventions.md); headings are unwrapped from 0 at t (the
    file may wrap them to [-π, π)). Raises :class:`DataFileError` naming the file for a missing
    file, an unreadable one or missing arrays, :class:`ShapeError` for arrays that do not line up.
    """
    path = Path(path)
    if not path.exists():
        raise DataFileError(f"windows file {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _WINDOW_ARRAYS if k not in z.files and k != "past"]
            if "past" not in z.files and "history" not in z.files:
                missing.insert(0, "past")
            if missing:
                raise DataFileError(
                    f"{str(path)!r} is not a windows file: arrays {missing} are missing "
                    f"(it has {sorted(z.files)})"
                )
            arrays = {k: z[k] for k in (*_WINDOW_ARRAYS, "history", "track") if k in z.files}
    except DataFileError:
        raise
    except Exception as exc:
        raise DataFileError(f"cannot read windows file {str(path)!r}: {exc}") from None
    future = arrays["future"]
    n = len(future)
    if future.ndim != 3 or future.shape[1:] != (HORIZON, 3):
        raise ShapeError(f"{str(path)!r}: future must be (N, {HORIZON}, 3), got {future.shape}")
    for k in ("past", "history"):
        if k in arrays and arrays[k].shape != (n, 4, 3):
            raise ShapeError(f"{str(path)!r}: {k} must be ({n}, 4, 3), got {arrays[k].shape}")
    for k in ("speed", "source", "log", "t", "track"):
        if k in arrays and arrays[k].shape != (n,):
            raise ShapeError(f"{str(path)!r}: {k} must be ({n},), got {arrays[k].shape}")
    past = arrays.get("past")
    if "history" in arrays:
        history = arrays["history"]
    else:
        assert past is not None  # checked above: past or history is there
        history = np.concatenate([past[:, 1:], np.zeros((n, 1, 3), past.dtype)], axis=1)
    # the file may wrap yaw to [-pi, pi); the conventions' headings are continuous from 0 at t
    future = future.astype(np.float64)
    future[..., 2] = np.unwrap(np.concatenate([np.zeros((n, 1)), future[..., 2]], 1), axis=1)[:, 1:]
    history = history.astype(np.float64)
    history[..., 2] = np.unwrap(history[..., ::-1, 2], axis=1)[:, ::-1]
    if past is not None:
        past = past.astype(np.float64)
        ph = np.concatenate([past[..., 2], np.zeros((n, 1))], 1)
        past[..., 2] = np.unwrap(ph[:, ::-1], axis=1)[:, ::-1][:, :4]
        past = np.ascontiguousarray(past, dtype=np.float32)
    from .._validate import check_finite

    for k in ("future", "speed", "t"):
        check_finite(np.asarray(arrays[k], np.float64), f"{str(path)!r}: {k}")
    return Windows(
        future=np.ascontiguousarray(future, dtype=np.float32),
        history=np.ascontiguousarray(history, dtype=np.float32),
        speed=arrays["speed"].astype(np.float32),
        source=arrays["source"].astype(str),
        log=arrays["log"].astype(str),
        t=arrays["t"].astype(np.float64),
        track=arrays["track"].astype(str) if "track" in arrays else None,
        past=past,
    )


def save_windows(path: str | Path, windows: Windows) -> None:
    """Write ``windows`` as a windows file that :func:`load_windows` and ``--data`` read back
    to the same arrays: ``future``, ``history``, ``speed``, ``source``, ``log``, ``t`` (and
    ``past`` and ``track`` where the windows have them), written atomically (a temporary
    sibling renamed into place). Windows without history (bare trajectories) are refused: a
    windows file promises a history; write them with
    :func:`~trajmem.data.write_trajectory_set` instead."""
    from ..storage import atomic

    if not isinstance(windows, Windows):
        raise ConfigError(f"save_windows needs trajmem.data.Windows, got {type(windows).__name__}")
    if not windows.has_history:
        raise ConfigError(
            "these windows have no history (bare trajectories): save them with "
            "trajmem.data.write_trajectory_set instead of as a windows file"
        )
    path = Path(path)
    if path.suffix != ".npz":
        raise ConfigError(f"a windows file is an .npz, got {str(path)!r}")
    arrays: dict[str, np.ndarray] = {
        "future": np.asarray(windows.future, np.float32),
        "history": np.asarray(windows.history, np.float32),
        "speed": np.asarray(windows.speed, np.float32),
        "source": np.asarray(windows.source).astype(str),
        "log": np.asarray(windows.log).astype(str),
        "t": np.asarray(windows.t, np.float64),
    }
    if windows.past is not None:
        arrays["past"] = np.asarray(windows.past, np.float32)
    if windows.track is not None:
        arrays["track"] = np.asarray(windows.track).astype(str)
    n = len(arrays["future"])
    for k, v in arrays.items():
        if len(v) != n:
            raise ShapeError(f"windows.{k} has {len(v)} rows, future has {n}")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]

    atomic.write_file(path, write)


def split_by_log(
    logs: np.ndarray | Windows,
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

    ``logs`` may be :class:`Windows` themselves: their ``log`` grouped by their ``source``
    (unless ``groups`` is given).
    """
    if isinstance(logs, Windows):
        groups = logs.source if groups is None else groups
        logs = logs.log_keys
    elif not isinstance(logs, (np.ndarray, list, tuple)):
        raise ConfigError(
            f"split_by_log needs Windows or an (N,) array of log ids, got {type(logs).__name__}"
        )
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
    ``|p(t+0.1) − p(t−0.1)| / 0.2``. The windows keep ``past`` (t−2.0 … t−0.5), so
    :func:`save_windows` writes them in the ``real_windows.npz`` schema.

    Example::

        windows, skipped = windows_from_log(t, x, y, yaw, log="drive-01", source="mycar")
        save_windows("mine.npz", windows)  # then: trajmem build m.h5 --data mine.npz
    """
    from .._validate import as_float_array

    arrays = [
        as_float_array(v, n, np.float64)
        for v, n in ((timestamps, "timestamps"), (x, "x"), (y, "y"), (yaw, "yaw"))
    ]
    ts, xs, ys, yaws = arrays
    for arr, name in zip(arrays, ("timestamps", "x", "y", "yaw")):
        if arr.ndim != 1 or arr.shape != ts.shape:
            raise ShapeError(f"{name} must be a 1-D array like timestamps {ts.shape}, got {arr.shape}")
        from .._validate import check_finite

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
            past=past,
        ),
        skipped,
    )
