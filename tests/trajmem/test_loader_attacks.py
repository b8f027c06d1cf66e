"""The field-format loaders refuse hostile or broken input by name: a ScenarioNet pickle, an
Argoverse 2 scenario or a scene file is either loaded as an object that passes the schema or
refused with a DataFileError naming the file — never another exception, never a crash, never an
allocation the file's size does not justify."""

from __future__ import annotations

import pickle
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import DATA_DIR, REPO, require
from trajmem.data.scenarionet import load_scenario_dict, recording_from_scenario
from trajmem.errors import DataFileError

SCENARIONET = DATA_DIR / "scenarionet_nuscenes_mini"
SMALL_PKL = SCENARIONET / "sd_nuscenes_v1.0-mini_scene-0757.pkl"
SCENES = DATA_DIR / "scenes_nuscenes_mini"


def _s(text: str) -> bytes:
    raw = text.encode()
    return b"\x8c" + bytes([len(raw)]) + raw  # SHORT_BINUNICODE


def _scenario_pickle(metadata_items: bytes) -> bytes:
    """A protocol-4 pickle of ``{"metadata": {...}, "tracks": {}, "map_features": {}}`` whose
    metadata items are given as raw opcodes (key, value, key, value …)."""
    return (
        b"\x80\x04}("  # PROTO 4, EMPTY_DICT, MARK
        + _s("metadata") + b"}(" + metadata_items + b"u"  # the metadata dict and its SETITEMS
        + _s("tracks") + b"}" + _s("map_features") + b"}"
        + b"u."  # the outer SETITEMS, STOP
    )  # fmt: skip


def _run_loader(path: Path) -> subprocess.CompletedProcess:
    code = (
        "import sys\n"
        "from trajmem.data.scenarionet import load_scenario_dict, recording_from_scenario\n"
        "from trajmem.errors import DataFileError\n"
        "try:\n"
        f"    recording_from_scenario(load_scenario_dict({str(path)!r}))\n"
        "except DataFileError as exc:\n"
        "    print('refused:', exc); sys.exit(3)\n"
    )
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_a_pickle_nested_a_million_deep_is_refused_without_a_crash(tmp_path):
    deep = b")" + b"\x85" * 1_000_000  # EMPTY_TUPLE then TUPLE1 a million times: ((((),),),)…
    path = tmp_path / "deep.pkl"
    path.write_bytes(_scenario_pickle(_s("sdc_id") + deep))
    out = _run_loader(path)
    assert out.returncode == 3, (out.returncode, out.stderr[-2000:])  # not a segfault (-11)
    assert "nested more than 64 deep" in out.stdout


def test_a_tiny_pickle_asking_for_a_huge_array_is_refused_before_allocating(tmp_path):
    huge = _s("numpy") + _s("ndarray") + b"\x93" + b"J" + struct.pack("<i", 150_000_000) + b"\x85R"
    path = tmp_path / "huge.pkl"
    path.write_bytes(_scenario_pickle(_s("ts") + huge))
    assert path.stat().st_size < 1000
    tracemalloc.start()
    try:
        with pytest.raises(DataFileError, match="refused before allocating"):
            load_scenario_dict(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50e6


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.__setitem__("tracks", []), "tracks must be a dict"),
        (lambda d: d.__setitem__("map_features", "x"), "map_features must be a dict"),
        (lambda d: d.__setitem__("metadata", [1]), "metadata must be a dict"),
        (lambda d: d["metadata"].__setitem__("sdc_id", [1]), "sdc_id must be a track id"),
        (lambda d: d["metadata"].__setitem__("ts", d["metadata"]["ts"][::-1]), "increase strictly"),
        (lambda d: d["metadata"].__setitem__("ts", "later"), "ts must be an array"),
        (lambda d: d.__setitem__("length", 10**12), "length must be a step count"),
        (lambda d: next(iter(d["tracks"].values())).__setitem__("state", 5), "no state dict"),
        (lambda d: next(iter(d["tracks"].values()))["state"].__setitem__("valid", None), "track"),
        (lambda d: next(iter(d["map_features"].values())).__setitem__("type", ("LANE",)), "type must be"),
        (lambda d: next(iter(d["map_features"].values())).__setitem__("polyline", "abc"), "map feature"),
    ],
)
def test_wrong_container_types_and_times_are_named(tmp_path, change, message):
    d = load_scenario_dict(require(SMALL_PKL))
    change(d)
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(d, protocol=4))
    with pytest.raises(DataFileError, match=message):
        recording_from_scenario(load_scenario_dict(path), name=str(path))


def _outcome_of(load, path: Path) -> str:
    try:
        load(path)
    except DataFileError:
        return "refused"
    return "loaded"


@settings(max_examples=120, deadline=None)
@given(st.data())
def test_mutated_scenarionet_pickles_load_or_are_refused_by_name(tmp_path_factory, data):
    raw = bytearray(require(SMALL_PKL).read_bytes())
    how = data.draw(st.sampled_from(["flip", "truncate", "splice"]))
    if how == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    elif how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i:i] = data.draw(st.binary(min_size=1, max_size=64))
    path = tmp_path_factory.mktemp("fuzz") / "m.pkl"
    path.write_bytes(bytes(raw))
    tracemalloc.start()
    try:
        _outcome_of(lambda p: recording_from_scenario(load_scenario_dict(p)), path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * len(raw) + 64e6  # bounded by the file, whatever the mutation


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_mutated_scenario_dicts_load_or_are_refused_by_name(tmp_path_factory, data):
    d = load_scenario_dict(require(SMALL_PKL))
    values = st.one_of(
        st.none(), st.integers(-5, 10**6), st.floats(allow_nan=True), st.text(max_size=5),
        st.lists(st.integers(0, 3), max_size=3), st.just(np.full(3, np.nan)), st.just({}),
    )  # fmt: skip
    node: object = d
    for _ in range(data.draw(st.integers(1, 4))):  # walk down to a random dict
        if not isinstance(node, dict) or not node:
            break
        key = data.draw(st.sampled_from(sorted(map(str, node.keys()))))
        child = next(v for k, v in node.items() if str(k) == key)
        if isinstance(child, dict) and child and data.draw(st.booleans()):
            node = child
            continue
        if data.draw(st.booleans()):
            node[next(k for k in node if str(k) == key)] = data.draw(values)
        else:
            del node[next(k for k in node if str(k) == key)]
        break
    path = tmp_path_factory.mktemp("fuzz") / "m.pkl"
    path.write_bytes(pickle.dumps(d, protocol=4))
    _outcome_of(lambda p: recording_from_scenario(load_scenario_dict(p)), path)


# -- Argoverse 2 -----------------------------------------------------------------------------
def _av2_copy(tmp_path: Path) -> tuple[Path, Path]:
    src = require(DATA_DIR / "av2_forecasting")
    parquet = next(src.glob("scenario_*.parquet"))
    mp = next(src.glob("log_map_archive_*.json"))
    out = tmp_path / "scn"
    out.mkdir()
    (out / parquet.name).write_bytes(parquet.read_bytes())
    (out / mp.name).write_bytes(mp.read_bytes())
    return out / parquet.name, out / mp.name


def test_av2_conflicting_duplicate_rows_are_refused(tmp_path):
    pytest.importorskip("av2", reason="the av2 package is not installed (pip install 'trajmem[av2]')")
    import pyarrow as pa
    import pyarrow.parquet as pq

    from trajmem.data import read_av2_scenario

    parquet, _ = _av2_copy(tmp_path)
    table = pq.read_table(parquet)
    df = table.to_pandas()
    row = df[df["track_id"] == "AV"].iloc[[10]].copy()
    row["position_x"] += 100.0  # the AV "moved 100 m" at the same timestep
    import pandas as pd

    both = pd.concat([df, row], ignore_index=True)
    pq.write_table(pa.Table.from_pandas(both, preserve_index=False), parquet)
    with pytest.raises(DataFileError, match="two different states at timestep"):
        read_av2_scenario(parquet)


@pytest.mark.parametrize("damage", ["empty_boundary", "nan"])
def test_av2_broken_maps_are_refused_by_name(tmp_path, damage):
    pytest.importorskip("av2", reason="the av2 package is not installed (pip install 'trajmem[av2]')")
    import json

    from trajmem.data import read_av2_scenario

    parquet, mp = _av2_copy(tmp_path)
    doc = json.loads(mp.read_text())
    lane = next(iter(doc["lane_segments"].values()))
    if damage == "empty_boundary":
        lane["left_lane_boundary"] = []
    else:
        lane["right_lane_boundary"][0]["x"] = float("nan")
    mp.write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match="lane|map"):
        read_av2_scenario(parquet)


# -- scene files -----------------------------------------------------------------------------
def _scene_arrays() -> dict:
    path = require(SCENES / "scene-0757.npz")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.__setitem__("lane_id", a["lane_id"][:3]), "lane ids for"),
        (lambda a: a.__setitem__("agent_type", a["agent_type"][:2]), "agent_type must be"),
        (lambda a: a["lane_polygons"].__setitem__((0, 0), np.nan), "NaN or infinite vertices"),
        (lambda a: a.__setitem__("lane_offsets", a["lane_offsets"][::-1].copy()), "offsets must rise"),
        (lambda a: a.__setitem__("meta_json", np.array("{not json")), "not a readable scene"),
        (lambda a: a.pop("ego"), "missing"),
    ],
)
def test_damaged_scene_files_are_refused_by_name(tmp_path, change, message):
    pytest.importorskip("shapely")
    from trajmem_models.labels import load_scene

    arrays = _scene_arrays()
    change(arrays)
    path = tmp_path / "scene-bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(DataFileError, match=message):
        load_scene(path)
    (tmp_path / "scene-zip.npz").write_bytes(b"PK\x03\x04 not a zip at all")
    with pytest.raises(DataFileError, match="not a readable scene"):
        load_scene(tmp_path / "scene-zip.npz")


def test_a_centre_line_where_the_ego_is_never_seen_again_is_named():
    pytest.importorskip("shapely")
    from trajmem.errors import ConfigError
    from trajmem_models.labels import load_scene

    sc = load_scene(require(SCENES / "scene-0757.npz"))
    sc.ego[100:] = np.nan
    with pytest.raises(ConfigError, match="not observed at or after step 150"):
        sc.centerline(150)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_mutated_scene_files_load_or_are_refused_by_name(tmp_path_factory, data):
    pytest.importorskip("shapely")
    from trajmem_models.labels import load_scene

    arrays = _scene_arrays()
    name = data.draw(st.sampled_from(sorted(arrays)))
    how = data.draw(st.sampled_from(["drop", "shrink", "nan", "retype", "scalar"]))
    a = arrays[name]
    if how == "drop":
        del arrays[name]
    elif how == "shrink" and a.ndim and len(a):
        arrays[name] = a[: data.draw(st.integers(0, len(a) - 1))]
    elif how == "nan" and a.dtype.kind == "f" and a.size:
        flat = a.copy().reshape(-1)
        flat[data.draw(st.integers(0, flat.size - 1))] = np.nan if data.draw(st.booleans()) else np.inf
        arrays[name] = flat.reshape(a.shape)
    elif how == "retype":
        arrays[name] = np.array(["x"] * max(a.size, 1))
    else:
        arrays[name] = np.array(7)
    path = tmp_path_factory.mktemp("fuzz") / "scene-x.npz"
    np.savez(path, **arrays)
    _outcome_of(load_scene, path)


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_mutated_av2_parquet_files_load_or_are_refused_by_name(tmp_path_factory, data):
    pytest.importorskip("av2", reason="the av2 package is not installed (pip install 'trajmem[av2]')")
    from trajmem.data import read_av2_scenario

    parquet, _ = _av2_copy(tmp_path_factory.mktemp("av2"))
    raw = bytearray(parquet.read_bytes())
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        for _ in range(data.draw(st.integers(1, 6))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    parquet.write_bytes(bytes(raw))
    _outcome_of(read_av2_scenario, parquet)
