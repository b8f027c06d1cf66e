"""ScenarioNet / MetaDrive scenario descriptions (``sd_*.pkl``) as :class:`Recording` s.

ScenarioNet's unified format (nuScenes, nuPlan, Waymo, Argoverse 2 and Lyft converted to one
schema) stores each scenario as a Python pickle of a dict: ``metadata`` (``sdc_id``, ``ts``,
``map``, …), ``tracks`` (``type`` and a ``state`` of ``position (T, 3)``, ``heading (T,)``,
``velocity (T, 2)``, ``valid (T,)``, ``length``/``width (T, 1)``), ``map_features`` (``type``,
``polyline``, ``polygon``) and ``dynamic_map_states``.

A pickle can run code when it is loaded, so these files are never read with ``pickle.load``:
:class:`RestrictedUnpickler` resolves only numpy arrays, dtypes and scalars and builtin
containers and values (:data:`ALLOWED_GLOBALS`); a file that asks for anything else is refused
with a :class:`~trajmem.errors.DataFileError` naming what it asked for, before it runs.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from .._progress import bar_disable
from ..errors import DataFileError, EmptyInputError, TrajmemError
from .recording import Recording, is_closed_ring, polyline, windows_of
from .windows import Windows

#: ``(module, name)`` pairs a ScenarioNet pickle may ask for: numpy arrays (both the numpy 1
#: and numpy 2 module paths), dtypes and scalars, and builtin containers and values.
ALLOWED_GLOBALS = frozenset(
    [
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        *(
            (m, n)
            for m in ("numpy.core.multiarray", "numpy._core.multiarray")
            for n in ("_reconstruct", "scalar")
        ),
        *((m, "_frombuffer") for m in ("numpy.core.numeric", "numpy._core.numeric")),
        ("collections", "defaultdict"),
        ("collections", "OrderedDict"),
        *(
            ("builtins", n)
            for n in (
                "dict",
                "list",
                "tuple",
                "set",
                "frozenset",
                "int",
                "float",
                "complex",
                "str",
                "bytes",
                "bool",
            )
        ),
    ]
)


#: the deepest nesting of containers a scenario may have (real ones: about 6)
MAX_DEPTH = 64
#: the most steps a scenario may have (ScenarioNet scenarios: 20 s at 10 Hz … minutes)
MAX_STEPS = 100_000


def _count(value: Any) -> int | None:
    """The element count of a shape-like argument (an int or a sequence of ints), else None."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, (int, np.integer)):
        return int(value)
    if (
        isinstance(value, (tuple, list))
        and value
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
    ):
        total = 1
        for v in value:
            total *= max(int(v), 0)
        return total
    return None


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`ALLOWED_GLOBALS` (``find_class`` refuses the rest,
    so no other callable is ever reached). Every callable it hands out is guarded: an argument
    that would allocate more than ``max_bytes`` (a shape, a length) is refused before the
    allocation, so a small file cannot make the reader allocate gigabytes."""

    def __init__(self, file: io.BufferedIOBase, *, name: str = "pickle", max_bytes: int = 1 << 30) -> None:
        super().__init__(file)
        self._name = name
        self._max_bytes = int(max_bytes)

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in ALLOWED_GLOBALS:
            raise DataFileError(
                f"{self._name}: the pickle asks for {module}.{name}, which is not a numpy array or a builtin "
                "container; refused (a ScenarioNet scenario holds only those, anything else could run code)"
            )
        if module.startswith("numpy.core.") and np.lib.NumpyVersion(np.__version__) >= "2.0.0":
            module = "numpy._core." + module.removeprefix("numpy.core.")
        target = super().find_class(module, name)
        if module == "builtins" and name == "bytes":
            return _bytes
        if not module.startswith("numpy") or name == "dtype":
            return target  # builtin containers and values: no call allocates beyond the file
        limit, where = self._max_bytes, self._name
        if target is np.ndarray:
            return _guarded_ndarray(limit, where)

        def guarded(*args: Any, **kwargs: Any) -> Any:
            for a in (*args, *kwargs.values()):
                n = _count(a)
                if n is not None and n * 8 > limit:
                    raise DataFileError(
                        f"{where}: the pickle asks {module}.{name} for {n:,} elements, more than "
                        f"a scenario of this file's size can hold; refused before allocating"
                    )
            if args and isinstance(args[0], type) and issubclass(args[0], _GuardedArray):
                args = (np.ndarray, *args[1:])  # _reconstruct(ndarray, ...): the real class
            return target(*args, **kwargs)

        return guarded


def _bytes(*args: Any) -> bytes:
    """``bytes`` as a pickle may call it, refusing ``bytes(n)`` of more than 256 MiB zeros."""
    if args and isinstance(args[0], (int, np.integer)) and int(args[0]) > (1 << 28):
        raise DataFileError(f"the pickle asks for bytes({int(args[0]):,}); refused before allocating")
    return bytes(*args)


class _GuardedArray(np.ndarray):
    """What :class:`RestrictedUnpickler` hands out for ``numpy.ndarray``: a type (``_reconstruct``
    needs one) whose construction checks the size first and makes a plain ``ndarray``."""

    limit = 1 << 30
    where = "pickle"

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        for a in (*args[:1], kwargs.get("shape")):
            n = _count(a)
            if n is not None and n * 8 > cls.limit:
                raise DataFileError(
                    f"{cls.where}: the pickle asks numpy.ndarray for {n:,} elements, more than a "
                    "scenario of this file's size can hold; refused before allocating"
                )
        return np.ndarray(*args, **kwargs)


def _guarded_ndarray(limit: int, where: str) -> type:
    return type("_GuardedArray", (_GuardedArray,), {"limit": limit, "where": where})


def _check_tree(obj: Any, where: str, max_depth: int = MAX_DEPTH) -> None:
    """Refuse containers nested deeper than ``max_depth`` (an iterative walk: comparing or
    hashing such an object would exhaust the C stack)."""
    stack: list[tuple[Any, int]] = [(obj, 0)]
    seen: set[int] = set()
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list, tuple, set, frozenset)):
            if id(item) in seen:
                continue
            seen.add(id(item))
            if depth >= max_depth:
                raise DataFileError(f"{where}: containers nested more than {max_depth} deep; refused")
            children = (v for kv in item.items() for v in kv) if isinstance(item, dict) else iter(item)
            stack.extend((c, depth + 1) for c in children)


def load_scenario_dict(path: str | Path) -> dict:
    """The raw scenario dict of one ScenarioNet ``.pkl`` through :class:`RestrictedUnpickler`
    (allocations bounded by the file's size, nesting by :data:`MAX_DEPTH`)."""
    p = Path(path)
    if not p.is_file():
        raise DataFileError(f"ScenarioNet scenario {str(p)!r} does not exist")
    try:
        raw = p.read_bytes()
        # from memory, not the file: a length field of a damaged opcode then reads what is
        # there instead of allocating what it claims (a file object's read(n) allocates n)
        obj = RestrictedUnpickler(io.BytesIO(raw), name=str(p), max_bytes=8 * len(raw) + (1 << 20)).load()
        _check_tree(obj, str(p))
    except DataFileError:
        raise
    except Exception as exc:
        raise DataFileError(
            f"cannot read ScenarioNet scenario {str(p)!r}: {type(exc).__name__}: {exc}"
        ) from None
    missing = [k for k in ("metadata", "tracks", "map_features") if not isinstance(obj, dict) or k not in obj]
    if missing:
        raise DataFileError(f"{str(p)!r} is not a ScenarioNet scenario: {missing} missing")
    return obj


def _check_schema(scenario: dict, name: str) -> None:
    """The container types and the time base of a scenario, checked before anything is built."""
    for key in ("metadata", "tracks", "map_features"):
        if not isinstance(scenario.get(key), dict):
            raise DataFileError(f"{name}: {key} must be a dict, got {type(scenario.get(key)).__name__}")
    for key in ("tracks", "map_features"):
        for k, v in scenario[key].items():
            if not isinstance(k, (str, int, np.integer)):
                raise DataFileError(f"{name}: {key} keys must be strings, got {type(k).__name__}")
            if not isinstance(v, dict):
                raise DataFileError(f"{name}: {key}[{k!r}] must be a dict, got {type(v).__name__}")
    md = scenario["metadata"]
    sdc = md.get("sdc_id")
    if not isinstance(sdc, (str, int, np.integer)):
        raise DataFileError(
            f"{name}: metadata.sdc_id must be a track id (a string), got {type(sdc).__name__}"
        )
    for key in ("scenario_id", "id", "dataset", "map"):
        if key in md and not isinstance(md[key], (str, int, np.integer)):
            raise DataFileError(f"{name}: metadata.{key} must be a string, got {type(md[key]).__name__}")
    length = scenario.get("length", 0)
    if not isinstance(length, (int, np.integer)) or isinstance(length, bool) or not 0 <= length <= MAX_STEPS:
        raise DataFileError(f"{name}: length must be a step count in 0..{MAX_STEPS}, got {length!r:.40}")
    ts = md.get("ts", [])
    if not isinstance(ts, (np.ndarray, list, tuple)):
        raise DataFileError(f"{name}: metadata.ts must be an array of seconds, got {type(ts).__name__}")
    arr = np.asarray(ts)
    if arr.dtype.kind not in "iuf" and arr.size:
        raise DataFileError(f"{name}: metadata.ts must be numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64).reshape(-1)
    if len(arr) > MAX_STEPS:
        raise DataFileError(f"{name}: metadata.ts has {len(arr):,} steps, more than {MAX_STEPS:,}")
    if len(arr) and not np.isfinite(arr).all():
        raise DataFileError(f"{name}: metadata.ts holds NaN or infinite times")
    if len(arr) > 1 and (np.diff(arr) <= 0).any():
        i = int(np.flatnonzero(np.diff(arr) <= 0)[0])
        raise DataFileError(
            f"{name}: metadata.ts must increase strictly: ts[{i + 1}] = {arr[i + 1]!r} "
            f"follows ts[{i}] = {arr[i]!r}"
        )
    rate = md.get("sample_rate", 0.1)
    if not isinstance(rate, (int, float, np.number)) or not np.isfinite(rate) or rate <= 0:
        raise DataFileError(
            f"{name}: metadata.sample_rate must be a positive number of seconds, got {rate!r:.40}"
        )
    for k, tr in scenario["tracks"].items():
        if not isinstance(tr.get("state"), dict):
            raise DataFileError(f"{name}: track {k!r} has no state dict")
        if "metadata" in tr and not isinstance(tr["metadata"], dict):
            raise DataFileError(f"{name}: track {k!r} metadata must be a dict")
        if not isinstance(tr.get("type", ""), str):
            raise DataFileError(f"{name}: track {k!r} type must be a string")
    for k, feat in scenario["map_features"].items():
        if not isinstance(feat.get("type", ""), str):
            raise DataFileError(f"{name}: map feature {k!r} type must be a string")


def _state(track: dict, t: int, where: str) -> np.ndarray:
    st = track.get("state")
    if not isinstance(st, dict):
        raise DataFileError(f"{where}: no state")
    try:
        pos = np.asarray(st["position"], np.float64)[:, :2]
        head = np.asarray(st["heading"], np.float64).reshape(-1)
        vel = np.asarray(st["velocity"], np.float64)[:, :2]
        valid = np.asarray(st["valid"]).reshape(-1).astype(bool)
        length = np.asarray(st["length"], np.float64).reshape(-1)
        width = np.asarray(st["width"], np.float64).reshape(-1)
    except (KeyError, IndexError, ValueError, TypeError) as exc:
        raise DataFileError(f"{where}: unreadable state ({type(exc).__name__}: {exc})") from None
    out = np.column_stack([pos, head, vel, length, width]) if len(pos) == t else None
    if out is None or out.shape != (t, 7) or valid.shape != (t,):
        raise DataFileError(f"{where}: state arrays must all have the scenario's {t} steps")
    out[~valid] = np.nan
    return out


def recording_from_scenario(scenario: dict, *, name: str = "scenario") -> Recording:
    """A :class:`Recording` of a raw ScenarioNet scenario dict.

    The ego is the track ``metadata["sdc_id"]``; every other track is an agent (in the file's
    order). Unobserved steps (``valid`` false) are NaN. Where the source stores the ego box with
    length < width (ScenarioNet's nuScenes conversion swaps them) the two are exchanged and
    ``meta["ego_size_swapped_in_source"]`` says so. Map features whose type starts with ``LANE``
    are lanes (centre line x, y; the polygon where the feature has one); road lines and road
    edges that are closed rings with an id ``boundary_*`` or a ``ROAD_EDGE`` type are the road
    boundaries; the rest are road lines.
    """
    if not isinstance(scenario, dict):
        raise DataFileError(f"{name}: a scenario is a dict, got {type(scenario).__name__}")
    _check_tree(scenario, name)
    _check_schema(scenario, name)
    try:
        return _recording(scenario, name)
    except DataFileError:
        raise
    except (TrajmemError, TypeError, AttributeError, ValueError, KeyError, IndexError) as exc:
        raise DataFileError(f"{name}: not a readable scenario ({type(exc).__name__}: {exc})") from None


def _recording(scenario: dict, name: str) -> Recording:
    md = scenario["metadata"]
    tracks = scenario["tracks"]
    sdc = md.get("sdc_id")
    if sdc not in tracks:
        raise DataFileError(f"{name}: the ego track sdc_id={sdc!r} is not among the tracks")
    ts: np.ndarray = np.asarray(md.get("ts", []), np.float64).reshape(-1)
    t = len(ts) if len(ts) else int(scenario.get("length", 0))
    if t < 2:
        raise DataFileError(f"{name}: the scenario has {t} steps")
    if not len(ts):
        ts = np.arange(t) * float(md.get("sample_rate", 0.1))
    ts = ts - ts[0]
    ego = _state(tracks[sdc], t, f"{name}: track {sdc!r}")
    swapped = bool(np.nanmedian(ego[:, 5]) < np.nanmedian(ego[:, 6]))
    if swapped:
        ego[:, [5, 6]] = ego[:, [6, 5]]
    ids = [k for k in tracks if k != sdc]
    agents = (
        np.stack([_state(tracks[k], t, f"{name}: track {k!r}") for k in ids]) if ids else np.zeros((0, t, 7))
    )
    lanes, lane_ids, lane_types, polygons, boundaries, lines, line_ids, line_types = ([] for _ in range(8))
    for fid, feat in scenario["map_features"].items():
        ftype = str(feat.get("type", ""))
        where = f"{name}: map feature {fid!r}"
        if ftype.startswith("LANE"):
            lanes.append(polyline(feat.get("polyline", ()), where))
            lane_ids.append(str(fid))
            lane_types.append(ftype)
            polygons.append(polyline(feat.get("polygon", ()), where + " polygon"))
        elif "polyline" in feat:
            pts = polyline(feat["polyline"], where)
            if is_closed_ring(pts) and (str(fid).startswith("boundary_") or ftype.startswith("ROAD_EDGE")):
                boundaries.append(pts)
            lines.append(pts)
            line_ids.append(str(fid))
            line_types.append(ftype)
    return Recording(
        name=str(md.get("scenario_id", md.get("id", name))),
        source=f"scenarionet/{md.get('dataset', 'unknown')}",
        ts=ts,
        ego=ego,
        agents=agents,
        agent_id=np.array([str(tracks[k].get("metadata", {}).get("object_id", k)) for k in ids], dtype=str),
        agent_type=np.array([str(tracks[k].get("type", "UNKNOWN")) for k in ids], dtype=str),
        lanes=tuple(lanes),
        lane_ids=tuple(lane_ids),
        lane_polygons=tuple(polygons),
        boundaries=tuple(boundaries),
        road_lines=tuple(lines),
        road_line_ids=tuple(line_ids),
        road_line_types=tuple(line_types),
        map_name=str(md.get("map", "")),
        meta={
            "format": "scenarionet",
            "dataset": str(md.get("dataset", "")),
            "scenario_id": str(md.get("scenario_id", md.get("id", name))),
            "scenario_token": str(md.get("scenario_token", "")),
            "ego_size_swapped_in_source": swapped,
            "lane_types": lane_types,
        },
    )


def scenario_files(path: str | Path) -> list[Path]:
    """The ``.pkl`` scenarios of a ScenarioNet file or database directory, searched recursively
    (a converted database keeps them in sub-folders; sorted by name; ScenarioNet's
    ``dataset_summary.pkl`` and ``dataset_mapping.pkl`` index files are not scenarios)."""
    p = Path(path)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise DataFileError(f"ScenarioNet path {str(p)!r} does not exist")
    files = sorted((f for f in p.rglob("*.pkl") if not f.name.startswith("dataset_")), key=lambda f: f.name)
    if not files:
        raise EmptyInputError(f"no ScenarioNet scenarios (*.pkl) in {str(p)!r}")
    return files


def read_scenarionet(path: str | Path, *, progress: bool = True) -> Iterator[Recording]:
    """The :class:`Recording` of every scenario of a ScenarioNet ``.pkl`` or directory, one at a
    time (files are read through :class:`RestrictedUnpickler`)."""
    files = scenario_files(path)
    for f in tqdm(files, desc="scenarionet", unit="scenario", disable=bar_disable(progress)):
        yield recording_from_scenario(load_scenario_dict(f), name=f.stem)


def from_scenarionet(path: str | Path, *, tracks: str = "ego", progress: bool = True) -> Windows:
    """Ego windows of every scenario of a ScenarioNet ``.pkl`` or directory (with
    ``tracks="vehicles"`` every vehicle's as well): ``source = "scenarionet/<dataset>"``, ``log``
    the scenario id. See :func:`read_scenarionet` for the scenes and :meth:`Recording.windows`."""
    return windows_of(read_scenarionet(path, progress=progress), tracks=tracks)
