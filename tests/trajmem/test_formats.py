"""The field's scenario formats: ScenarioNet pickles (through a restricted unpickler) and
Argoverse 2 motion-forecasting scenarios (through the ``av2`` package), on the original files in
../shared/data."""

from __future__ import annotations

import builtins
import json
import os
import pickle

import numpy as np
import pytest

import trajmem
from trajmem.data import Recording, from_av2_scenario, from_scenarionet, read_av2_scenario, read_scenarionet
from trajmem.errors import ConfigError, DataFileError, EmptyInputError, ShapeError

from ..conftest import DATA_DIR, require

SCENARIONET = DATA_DIR / "scenarionet_nuscenes_mini"
SCENES = DATA_DIR / "scenes_nuscenes_mini"
AV2 = DATA_DIR / "av2_forecasting"


@pytest.fixture(scope="module")
def recordings():
    return list(read_scenarionet(require(SCENARIONET), progress=False))


def _same(a, b, what):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, what
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=what)
    np.testing.assert_allclose(
        a, b, rtol=0, atol=1e-3 * (1 + np.nanmax(np.abs(b), initial=0) * 1e-4), err_msg=what
    )


def test_scenarionet_reproduces_the_converted_nuscenes_scenes(recordings):
    require(SCENES)
    assert [r.name for r in recordings] == sorted(p.stem for p in SCENES.glob("scene-*.npz"))
    for r in recordings:
        with np.load(SCENES / f"{r.name}.npz", allow_pickle=False) as z:
            _same(r.ego, z["ego"], f"{r.name} ego")
            _same(r.agents, z["agents"], f"{r.name} agents")
            assert (
                r.agent_id.tolist() == z["agent_id"].tolist()
                and r.agent_type.tolist() == z["agent_type"].tolist()
            )
            assert list(r.lane_ids) == z["lane_id"].tolist()
            _same(np.concatenate(r.lanes), z["lanes"], f"{r.name} lanes")
            _same(np.concatenate(r.lane_polygons), z["lane_polygons"], f"{r.name} lane polygons")
            np.testing.assert_array_equal(np.cumsum([0, *map(len, r.lanes)]), z["lane_offsets"])
            np.testing.assert_array_equal(
                np.cumsum([0, *map(len, r.lane_polygons)]), z["lane_polygon_offsets"]
            )
            assert list(r.road_line_ids) == z["road_line_id"].tolist()
            _same(np.concatenate(r.road_lines), z["road_lines"], f"{r.name} road lines")
            assert len(r.boundaries) == sum(i.startswith("boundary_") for i in z["road_line_id"].tolist())
            assert r.map_name == str(z["map_name"]) and r.meta["scenario_token"] == str(z["scene_token"])
            assert r.meta["ego_size_swapped_in_source"] == bool(z["ego_size_swapped_in_source"])
            _same(r.ts, z["ts"], f"{r.name} ts")


def test_scenarionet_windows_are_the_egos_with_a_log_per_scenario(recordings):
    w = from_scenarionet(SCENARIONET, progress=False)
    first = recordings[0]
    own = w.subset(w.log == first.name)
    assert set(w.source.tolist()) == {"scenarionet/nuscenes"} and len(set(w.log.tolist())) == 7
    assert (own.track == "ego").all() and own.future.shape[1:] == (8, 3)
    # the first window sits 2 s in: its future at +4 s is the ego's displacement in its own frame
    i0, i4 = 20, 60
    x0, y0, h0 = first.ego[i0, :3]
    d = first.ego[i4, :2] - (x0, y0)
    ahead = np.array([np.cos(h0) * d[0] + np.sin(h0) * d[1], -np.sin(h0) * d[0] + np.cos(h0) * d[1]])
    np.testing.assert_allclose(own.future[0, -1, :2], ahead, atol=1e-3)
    vehicles = from_scenarionet(
        SCENARIONET / "sd_nuscenes_v1.0-mini_scene-0061.pkl", tracks="vehicles", progress=False
    )
    assert len(vehicles) > len(own) and set(vehicles.log.tolist()) == {first.name}
    mem = trajmem.TrajectoryMemory.build(
        vehicles.future, trajmem.encoders.FourierEncoder(), metadata=vehicles.metadata()
    )
    assert "track" in mem.metadata


class _RunsCode:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_that_would_run_code_is_refused_without_running(tmp_path):
    marker = tmp_path / "ran"
    evil = tmp_path / "sd_evil.pkl"
    evil.write_bytes(pickle.dumps({"metadata": {}, "tracks": {}, "map_features": _RunsCode(str(marker))}))
    with pytest.raises(DataFileError, match=r"asks for (posix|os|nt)\.system.*refused"):
        list(read_scenarionet(evil, progress=False))
    assert not marker.exists()
    for name, obj in (("eval", builtins.eval), ("getattr", builtins.getattr)):
        (tmp_path / f"{name}.pkl").write_bytes(b"\x80\x04c" + b"builtins\n" + name.encode() + b"\n)R.")
        with pytest.raises(DataFileError, match=f"builtins.{name}"):
            list(read_scenarionet(tmp_path / f"{name}.pkl", progress=False))
        assert obj  # the builtin itself is untouched


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"\x80\x04not a pickle", "cannot read ScenarioNet"),
        (pickle.dumps([1, 2, 3]), "not a ScenarioNet scenario"),
        (pickle.dumps({"metadata": {"sdc_id": "ego"}, "tracks": {}, "map_features": {}}), "sdc_id='ego'"),
    ],
)
def test_broken_scenarionet_files_are_named(tmp_path, payload, match):
    f = tmp_path / "sd_x.pkl"
    f.write_bytes(payload)
    with pytest.raises(DataFileError, match=match):
        list(read_scenarionet(f, progress=False))
    (tmp_path / "empty").mkdir()
    with pytest.raises(EmptyInputError, match="no ScenarioNet scenarios"):
        from_scenarionet(tmp_path / "empty")
    with pytest.raises(DataFileError, match="does not exist"):
        from_scenarionet(tmp_path / "none")


@pytest.fixture(scope="module")
def parquet():
    pytest.importorskip("av2", reason="the av2 package is not installed (pip install 'trajmem[av2]')")
    return next(require(AV2).glob("scenario_*.parquet"))


def test_av2_windows_equal_the_av2_rows_of_real_windows(windows, parquet):
    w = from_av2_scenario(parquet)
    ref = windows.subset((windows.source == "av2") & (windows.log == w.log[0]))
    assert len(w) == len(ref) == 10
    np.testing.assert_array_equal(w.future, ref.future)
    np.testing.assert_array_equal(w.history, ref.history)
    np.testing.assert_array_equal(w.speed, ref.speed)
    np.testing.assert_array_equal(w.t, ref.t)
    more = from_av2_scenario(parquet, tracks="vehicles")
    assert len(more) > len(w) and (more.track == "ego").sum() == len(w)
    np.testing.assert_array_equal(more.future[more.track == "ego"], w.future)


def test_av2_recording_holds_the_map_and_the_tracks(parquet):
    rec = read_av2_scenario(parquet)
    assert rec.agents.shape == (57, 110, 7) and len(rec.lanes) == 71 and len(rec.boundaries) == 2
    assert rec.meta["ego_reference"] == "rear_axle" and rec.map_name == "austin"
    assert all(len(p) >= 4 and np.allclose(p[0], p[-1]) for p in rec.lane_polygons)
    assert set(rec.agent_type.tolist()) <= {
        "VEHICLE",
        "PEDESTRIAN",
        "STATIC",
        "RIDERLESS_BICYCLE",
        "BACKGROUND",
    }
    with pytest.raises(DataFileError, match="does not exist"):
        read_av2_scenario(parquet.with_name("scenario_missing.parquet"))


def test_av2_without_the_package_names_the_extra(monkeypatch):
    real_import = builtins.__import__

    def no_av2(name, *a, **k):
        if name.startswith("av2"):
            raise ImportError(name)
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_av2)
    for mod in [m for m in list(__import__("sys").modules) if m.startswith("av2")]:
        monkeypatch.delitem(__import__("sys").modules, mod)
    with pytest.raises(ConfigError, match=r"trajmem\[av2\]"):
        read_av2_scenario(AV2 / "scenario_x.parquet")


def test_a_recording_checks_its_shapes():
    t = np.arange(3) * 0.1
    base = dict(name="r", source="s", ts=t, ego=np.zeros((3, 7)), agents=np.zeros((0, 3, 7)),
                agent_id=np.array([], str), agent_type=np.array([], str), lanes=(), lane_ids=(),
                lane_polygons=(), boundaries=())  # fmt: skip
    Recording(**base)
    with pytest.raises(ShapeError, match=r"ego must be \(3, 7\)"):
        Recording(**{**base, "ego": np.zeros((3, 6))})
    with pytest.raises(ShapeError, match="lanes"):
        Recording(**{**base, "lanes": (np.zeros((2, 2)),)})
    with pytest.raises(EmptyInputError, match="no 6-s stretch"):
        Recording(**base).windows()
    with pytest.raises(ConfigError, match="tracks must be"):
        Recording(**base).windows(tracks="all")


def test_build_takes_the_field_formats_directly(tmp_path, capsys, parquet):
    from trajmem.cli import main

    out = tmp_path / "sn.h5"
    assert main(["build", str(out), "--scenarionet", str(SCENARIONET), "--split", "all", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    mem = trajmem.TrajectoryMemory.load(out)
    assert report["n"] == len(mem) == len(from_scenarionet(SCENARIONET, progress=False))
    assert set(mem.metadata["log"]) == {p.stem[-10:] for p in SCENARIONET.glob("*.pkl")}  # Windows.log
    assert set(mem.metadata["source"]) == {"scenarionet/nuscenes"}
    av = tmp_path / "av2.h5"
    assert (
        main(["build", str(av), "--av2", str(AV2), "--split", "all", "--tracks", "vehicles", "--quiet"]) == 0
    )
    m2 = trajmem.TrajectoryMemory.load(av)
    assert (m2.metadata["track"] == "ego").sum() == 10 and len(m2) > 10
    # one scenario holds no held-out log: the default split says so instead of building nothing
    assert main(["build", str(tmp_path / "x.h5"), "--av2", str(AV2), "--quiet"]) == 0
    assert main(["search", str(av), "--av2", str(AV2), "--k", "3"]) == 2
    assert "--split all" in capsys.readouterr().err
