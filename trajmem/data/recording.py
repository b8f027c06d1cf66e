"""One recorded scene (ego, agents, map) in the world frame, whatever format it came from.

A :class:`Recording` is what the field's formats (:mod:`.scenarionet`, :mod:`.av2`) are read
into: numpy arrays in the schema of ``scenes_nuscenes_mini`` (docs/data.md), with no geometry
library behind it. :meth:`Recording.windows` cuts the ego windows a memory or a query needs;
``trajmem_models.labels.Scene.from_recording`` makes the scene the evaluators score.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, EmptyInputError, ShapeError
from .windows import Windows, windows_from_log

STATE_FIELDS = ("x", "y", "heading", "vx", "vy", "length", "width")


@dataclass(frozen=True)
class Recording:
    """A recorded scene at a fixed rate, world frame, metres, radians, seconds.

    ``ego (T, 7)`` and ``agents (A, T, 7)`` hold ``[x, y, heading, vx, vy, length, width]``
    (:data:`STATE_FIELDS`) of the pose the source records (box centres for ScenarioNet; the
    AV's city pose for Argoverse 2), NaN where a track is not observed; ``ts (T,)`` seconds
    from the first step. ``agent_id``/``agent_type (A,)`` strings (types as the source names
    them: ``VEHICLE``, ``PEDESTRIAN``, ``CYCLIST``, …). Lane centre lines ``lanes`` (``(P, 2)``
    each, in driving direction) with their ``lane_ids`` and ``lane_polygons`` (aligned with
    ``lanes``, ``(0, 2)`` where the source has none); ``boundaries``: closed rings outlining
    the drivable road area; ``road_lines``: painted lines and open road edges with their ids and
    types. ``meta`` records where it came from (file, dataset, scenario id, …)."""

    name: str
    source: str
    ts: np.ndarray
    ego: np.ndarray
    agents: np.ndarray
    agent_id: np.ndarray
    agent_type: np.ndarray
    lanes: tuple[np.ndarray, ...]
    lane_ids: tuple[str, ...]
    lane_polygons: tuple[np.ndarray, ...]
    boundaries: tuple[np.ndarray, ...]
    road_lines: tuple[np.ndarray, ...] = ()
    road_line_ids: tuple[str, ...] = ()
    road_line_types: tuple[str, ...] = ()
    map_name: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = len(self.ts)
        if self.ts.shape != (t,) or t < 2:
            raise ShapeError(f"recording {self.name!r}: ts must be (T,) with T >= 2, got {self.ts.shape}")
        if self.ego.shape != (t, 7):
            raise ShapeError(f"recording {self.name!r}: ego must be ({t}, 7), got {self.ego.shape}")
        if self.agents.ndim != 3 or self.agents.shape[1:] != (t, 7):
            raise ShapeError(f"recording {self.name!r}: agents must be (A, {t}, 7), got {self.agents.shape}")
        a = len(self.agents)
        for name in ("agent_id", "agent_type"):
            if np.shape(getattr(self, name)) != (a,):
                raise ShapeError(
                    f"recording {self.name!r}: {name} must be ({a},), got {np.shape(getattr(self, name))}"
                )
        if not (len(self.lanes) == len(self.lane_ids) == len(self.lane_polygons)):
            raise ShapeError(
                f"recording {self.name!r}: {len(self.lanes)} lanes, {len(self.lane_ids)} lane ids and "
                f"{len(self.lane_polygons)} lane polygons must align"
            )
        if not (len(self.road_lines) == len(self.road_line_ids) == len(self.road_line_types)):
            raise ShapeError(f"recording {self.name!r}: road lines, their ids and types must align")

    @property
    def dt(self) -> float:
        """The step in seconds."""
        return float(self.ts[1] - self.ts[0])

    def windows(self, *, tracks: str = "ego", stride: float = 0.5) -> Windows:
        """Ego-frame windows (:func:`~trajmem.data.windows_from_log`) of the ego or, with
        ``tracks="vehicles"``, of the ego and every ``VEHICLE`` agent (extra memory rows).

        Every window has ``source`` = this recording's source and ``log`` = its name (all
        tracks of one scene are one log, so ``exclude={"log": ...}`` removes them together);
        ``track`` is ``"ego"`` or the agent id. Only observed poses are used; a window that
        would bridge an unobserved stretch longer than 0.3 s is skipped."""
        if tracks not in ("ego", "vehicles"):
            raise ConfigError(f"tracks must be 'ego' or 'vehicles', got {tracks!r}")
        states = [("ego", self.ego)]
        if tracks == "vehicles":
            states += [
                (str(i), self.agents[k])
                for k, (i, ty) in enumerate(zip(self.agent_id, self.agent_type))
                if str(ty) == "VEHICLE"
            ]
        parts = []
        for track, s in states:
            ok = np.isfinite(s[:, :3]).all(1)
            if ok.sum() < 2 or self.ts[ok][-1] - self.ts[ok][0] < 6.0:
                continue  # too short for one 2 s + 4 s window
            w, _ = windows_from_log(
                self.ts[ok], s[ok, 0], s[ok, 1], s[ok, 2], log=self.name, source=self.source, stride=stride
            )
            if len(w):
                parts.append(w.with_track(track))
        if not parts:
            raise EmptyInputError(
                f"recording {self.name!r} ({self.ts[-1] - self.ts[0]:.1f} s) holds no 6-s stretch of "
                f"observed {'ego' if tracks == 'ego' else 'vehicle'} poses for a window"
            )
        return concat_windows(parts)


def windows_of(recordings: Iterable[Recording], *, tracks: str = "ego") -> Windows:
    """The windows of several recordings one after another; a recording too short for one
    window is skipped (an error only when none has a window)."""
    parts, short = [], []
    for r in recordings:
        try:
            parts.append(r.windows(tracks=tracks))
        except EmptyInputError:
            short.append(r.name)
    if not parts:
        raise EmptyInputError(f"no recording holds a 6-s stretch of observed poses (tried {short})")
    return concat_windows(parts)


def concat_windows(parts: list[Windows]) -> Windows:
    """The rows of several :class:`Windows` one after another (``track`` and ``past`` kept where
    every part has one)."""
    if not isinstance(parts, (list, tuple)) or not all(isinstance(p, Windows) for p in parts):
        raise ConfigError("concat_windows needs a list of trajmem.data.Windows")
    if not parts:
        raise EmptyInputError("no windows to concatenate")
    tracks = [p.track for p in parts]
    pasts = [p.past for p in parts]
    return Windows(
        future=np.concatenate([p.future for p in parts]),
        history=np.concatenate([p.history for p in parts]),
        speed=np.concatenate([p.speed for p in parts]),
        source=np.concatenate([p.source.astype(str) for p in parts]),
        log=np.concatenate([p.log.astype(str) for p in parts]),
        t=np.concatenate([p.t for p in parts]),
        track=None
        if any(t is None for t in tracks)
        else np.concatenate([np.asarray(t, str) for t in tracks]),
        past=None if any(p is None for p in pasts) else np.concatenate(pasts),  # type: ignore[arg-type]
        has_history=all(p.has_history for p in parts),
    )


def polyline(points: object, what: str) -> np.ndarray:
    """``(P, 2)`` float64 x, y of a source polyline (extra columns such as z or a direction
    dropped), with an error naming ``what`` for anything else."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{what}: expected (P, 2+) numbers, got {type(points).__name__} ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] < 2:
        if arr.size == 0:
            return np.zeros((0, 2))
        raise ShapeError(f"{what}: expected (P, 2+) points, got shape {arr.shape}")
    if not np.isfinite(arr[:, :2]).all():
        raise ShapeError(f"{what}: the points hold NaN or infinite coordinates")
    return np.ascontiguousarray(arr[:, :2])


def is_closed_ring(points: np.ndarray) -> bool:
    """Whether ``points (P, 2)`` is a closed ring (at least 4 points, first == last)."""
    return len(points) >= 4 and bool(np.allclose(points[0], points[-1], atol=1e-6, rtol=0))
