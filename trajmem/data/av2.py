"""Argoverse 2 motion-forecasting scenarios as :class:`Recording` s, through the ``av2`` package.

A scenario is a folder ``<scenario_id>/`` holding ``scenario_<id>.parquet`` (11 s of tracks at
10 Hz) and its vector map ``log_map_archive_<id>.json``; both are read by the ``av2`` package
itself (``load_argoverse_scenario_parquet``, ``ArgoverseStaticMap.from_json``: ``pip install
'trajmem[av2]'``, after the CPU build of torch, which ``av2`` requires).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from .._optional import require
from .._progress import bar_disable
from ..errors import DataFileError, EmptyInputError, TrajmemError
from .recording import Recording, is_closed_ring, polyline, windows_of
from .windows import Windows

#: AV2 object types as the evaluators name them (the others, e.g. ``static``, ``background``,
#: ``construction``, ``riderless_bicycle``, ``unknown``, are kept upper-cased: static obstacles).
AV2_TYPES = {
    "vehicle": "VEHICLE",
    "bus": "VEHICLE",
    "pedestrian": "PEDESTRIAN",
    "cyclist": "CYCLIST",
    "motorcyclist": "CYCLIST",
}
#: AV2 records no box sizes: ``(length, width)`` in m assumed per object type (``meta`` says so).
AV2_BOX_SIZES = {
    "vehicle": (4.5, 1.9),
    "bus": (12.0, 2.6),
    "pedestrian": (0.6, 0.6),
    "cyclist": (1.8, 0.7),
    "motorcyclist": (2.1, 0.8),
    "riderless_bicycle": (1.8, 0.6),
}
#: The AV (a Ford Fusion Hybrid): its city pose is the egovehicle frame, whose origin is the
#: centre of the rear axle.
AV_BOX_SIZE = (4.87, 1.85)
DEFAULT_BOX_SIZE = (1.0, 1.0)


def _map_beside(parquet: Path) -> Path:
    maps = sorted(parquet.parent.glob("log_map_archive_*.json"))
    if len(maps) != 1:
        raise DataFileError(
            f"give map_json: {len(maps)} log_map_archive_*.json files lie beside {str(parquet)!r} "
            "(expected one)"
        )
    return maps[0]


def read_av2_scenario(parquet: str | Path, map_json: str | Path | None = None) -> Recording:
    """The :class:`Recording` of one AV2 motion-forecasting scenario: the ``AV`` track as the
    ego (its city pose, the rear axle; ``meta["ego_reference"] = "rear_axle"``), every other
    track as an agent (types :data:`AV2_TYPES`, assumed sizes :data:`AV2_BOX_SIZES`), the lane
    segments' centre lines (``get_lane_segment_centerline``, in driving direction) and polygons
    (``polygon_boundary``), and the drivable areas as the road boundaries. ``map_json`` defaults
    to the one ``log_map_archive_*.json`` beside the parquet."""
    ser = require("av2.datasets.motion_forecasting.scenario_serialization", "av2", "reading AV2 scenarios")
    map_api = require("av2.map.map_api", "av2", "reading AV2 maps")
    parquet = Path(parquet)
    if not parquet.is_file():
        raise DataFileError(f"AV2 scenario {str(parquet)!r} does not exist")
    map_path = _map_beside(parquet) if map_json is None else Path(map_json)
    if not map_path.is_file():
        raise DataFileError(f"AV2 map {str(map_path)!r} does not exist")
    try:
        scenario = ser.load_argoverse_scenario_parquet(parquet)
        static_map = map_api.ArgoverseStaticMap.from_json(map_path)
    except Exception as exc:
        raise DataFileError(
            f"cannot read AV2 scenario {str(parquet)!r}: {type(exc).__name__}: {exc}"
        ) from None
    try:
        return _recording(scenario, static_map, parquet)
    except DataFileError:
        raise
    except (TrajmemError, TypeError, AttributeError, ValueError, KeyError, IndexError) as exc:
        raise DataFileError(
            f"{str(parquet)!r}: not a readable AV2 scenario ({type(exc).__name__}: {exc})"
        ) from None


def _points(points: object, what: str) -> np.ndarray:
    """``(P, 2)`` finite x, y of a map polyline with at least two points, or a DataFileError."""
    try:
        arr = polyline(points, what)
    except TrajmemError as exc:
        raise DataFileError(str(exc)) from None
    if len(arr) < 2:
        raise DataFileError(f"{what}: needs at least two points, got {len(arr)}")
    return arr


def _recording(scenario: Any, static_map: Any, parquet: Path) -> Recording:
    stamps = np.asarray(scenario.timestamps_ns, np.int64)
    if len(stamps) > 1 and (np.diff(stamps) <= 0).any():
        raise DataFileError(f"{str(parquet)!r}: the scenario's time stamps do not increase strictly")
    t = len(stamps)
    if t < 2:
        raise DataFileError(f"{str(parquet)!r}: the scenario has {t} time steps")
    ts = (stamps - stamps[0]) * 1e-9
    ego, agents, ids, types = None, [], [], []
    for track in scenario.tracks:
        kind = str(track.object_type.value)
        size = AV_BOX_SIZE if track.track_id == "AV" else AV2_BOX_SIZES.get(kind, DEFAULT_BOX_SIZE)
        state = np.full((t, 7), np.nan)
        seen = np.zeros(t, bool)
        for s in track.object_states:
            if 0 <= s.timestep < t:
                row = np.array((*s.position, s.heading, *s.velocity, *size), np.float64)
                if seen[s.timestep] and not np.array_equal(row, state[s.timestep], equal_nan=True):
                    raise DataFileError(
                        f"{str(parquet)!r}: track {track.track_id!r} has two different states at "
                        f"timestep {s.timestep} ({state[s.timestep, :3].tolist()} and {row[:3].tolist()})"
                    )
                seen[s.timestep] = True
                state[s.timestep] = row
        if track.track_id == "AV":
            ego = state
        else:
            agents.append(state)
            ids.append(str(track.track_id))
            types.append(AV2_TYPES.get(kind, kind.upper()))
    if ego is None:
        raise DataFileError(f"{str(parquet)!r} has no AV track")
    lanes, lane_ids, polygons, lane_types = [], [], [], []
    where = f"{str(parquet)!r}: map"
    for lid, seg in static_map.vector_lane_segments.items():
        try:
            centre = static_map.get_lane_segment_centerline(lid)
        except Exception as exc:  # noqa: BLE001 - av2's interpolation of a broken boundary
            raise DataFileError(
                f"{where}: lane {lid!r} has no centre line ({type(exc).__name__}: {exc})"
            ) from None
        lanes.append(_points(centre, f"{where}: lane {lid!r} centre line"))
        lane_ids.append(str(lid))
        polygons.append(_points(seg.polygon_boundary, f"{where}: lane {lid!r} polygon"))
        lane_types.append(str(seg.lane_type.value))
    areas = []
    for aid, area in static_map.vector_drivable_areas.items():
        ring = _points(area.xyz, f"{where}: drivable area {aid!r}")
        if not is_closed_ring(ring):
            ring = np.concatenate([ring, ring[:1]])
        areas.append(ring)
    return Recording(
        name=str(scenario.scenario_id),
        source="av2",
        ts=ts,
        ego=ego,
        agents=np.stack(agents) if agents else np.zeros((0, t, 7)),
        agent_id=np.array(ids, dtype=str),
        agent_type=np.array(types, dtype=str),
        lanes=tuple(lanes),
        lane_ids=tuple(lane_ids),
        lane_polygons=tuple(polygons),
        boundaries=tuple(areas),
        map_name=str(scenario.city_name),
        meta={
            "format": "av2-motion-forecasting",
            "scenario_id": str(scenario.scenario_id),
            "focal_track_id": str(scenario.focal_track_id),
            "city": str(scenario.city_name),
            "ego_reference": "rear_axle",
            "box_sizes": "assumed per type (AV2 records none)",
            "lane_types": lane_types,
        },
    )


def scenario_parquets(path: str | Path) -> list[Path]:
    """The ``scenario_*.parquet`` files of an AV2 scenario file or a directory of scenario
    folders (searched recursively, sorted)."""
    p = Path(path)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise DataFileError(f"AV2 path {str(p)!r} does not exist")
    files = sorted(p.rglob("scenario_*.parquet"))
    if not files:
        raise EmptyInputError(f"no AV2 scenarios (scenario_*.parquet) under {str(p)!r}")
    return files


def read_av2(path: str | Path, *, progress: bool = True) -> Iterator[Recording]:
    """The :class:`Recording` of every AV2 scenario under ``path`` (each with the map beside it)."""
    files = scenario_parquets(path)
    for f in tqdm(files, desc="av2", unit="scenario", disable=bar_disable(progress)):
        yield read_av2_scenario(f)


def from_av2_scenario(
    parquet: str | Path, map_json: str | Path | None = None, *, tracks: str = "ego"
) -> Windows:
    """Windows of the AV of one AV2 scenario (with ``tracks="vehicles"`` of every vehicle track
    too, as extra memory rows): ``source = "av2"``, ``log`` the scenario id, ``t`` seconds from
    its first time step — the ``av2`` rows of ``real_windows.npz`` were made this way. The map
    is read as well (``map_json``, by default the one beside the parquet)."""
    return read_av2_scenario(parquet, map_json).windows(tracks=tracks)


def from_av2(path: str | Path, *, tracks: str = "ego", progress: bool = True) -> Windows:
    """Windows of every AV2 scenario under ``path`` (see :func:`from_av2_scenario`)."""
    return windows_of(read_av2(path, progress=progress), tracks=tracks)
