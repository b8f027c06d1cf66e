"""A new user's path: one log identity, no exclusion that silently excludes nothing, producers
that refuse data they cannot use, the sharded and FAISS paths excluding like the single memory,
own logs in and out through files, and the extras named by the messages."""

from __future__ import annotations

import json
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import trajmem
from tests.conftest import DATA_DIR, require
from trajmem.cli import main
from trajmem.errors import ConfigError, MetadataError

SCENARIONET = DATA_DIR / "scenarionet_nuscenes_mini"


def _own_share(res, logs) -> float:
    return float((np.asarray(res.metadata["log"]) == np.asarray(logs)[:, None]).mean())


# -- 1. one log identity ------------------------------------------------------------------
def test_exclusion_by_log_on_a_scenarionet_memory_removes_every_own_log_row():
    w = trajmem.data.from_scenarionet(require(SCENARIONET), tracks="vehicles", progress=False)
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(w.future, enc, metadata=w.metadata(), progress=False)
    assert set(mem.metadata["log"].tolist()) == set(w.log.tolist())  # the same value everywhere
    q = trajmem.OracleProducer(enc).produce(w)
    assert _own_share(mem.search(q, 5), w.log) > 0.5  # without the exclusion: mostly its own log
    res = mem.search(q, 5, exclude={"log": w.log})
    assert _own_share(res, w.log) == 0.0
    with pytest.raises(MetadataError, match=r"spelled 'scene-\d+'"):  # the other spelling: refused
        mem.search(q, 5, exclude={"log": w.log_keys})


def test_an_exclusion_that_matches_nothing_warns_naming_the_column_and_its_values():
    s = trajmem.synth.generate(200, seed=42)
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future, enc, metadata=s.windows().metadata(), progress=False)
    q = trajmem.OracleProducer(enc).produce(s.future[:4])
    with pytest.warns(trajmem.ExclusionWarning, match=r"exclude\['log'\] excludes nothing.*'synth-42-00000'"):
        mem.search(q, 3, exclude={"log": np.full(4, "elsewhere")})
    with pytest.raises(MetadataError, match="spelled"):
        mem.search(q, 3, exclude={"log": np.full(4, "synth/synth-42-00000")})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a matching exclusion says nothing
        mem.search(q, 3, exclude={"log": s.log[:4]})


def test_generated_sets_of_two_seeds_share_no_log_and_metadata_refuses_a_log_of_two_sources():
    a, b = trajmem.synth.generate(50, seed=1), trajmem.synth.generate(50, seed=2)
    assert not set(a.log.tolist()) & set(b.log.tolist())
    w = trajmem.data.concat_windows([a.windows(), b.windows()])
    w2 = trajmem.data.Windows(**{**w.__dict__, "source": np.array(["x"] * 50 + ["y"] * 50),
                                 "log": np.array(["same"] * 100)})  # fmt: skip
    with pytest.raises(MetadataError, match=r"log 'same' occurs in sources \['x', 'y'\]"):
        w2.metadata()
    assert set(w2.qualified().metadata()["log"].tolist()) == {"x/same", "y/same"}


# -- 2. producers that need a history, on data without one ---------------------------------
def test_search_on_futures_without_history_names_the_producer(tmp_path, capsys):
    fut = trajmem.synth.trajectories(100, seed=42)
    np.save(tmp_path / "futures.npy", fut)
    assert main(["build", str(tmp_path / "m.h5"), "--data", str(tmp_path / "futures.npy"), "--quiet"]) == 0
    capsys.readouterr()
    rc = main(["search", str(tmp_path / "m.h5"), "--data", str(tmp_path / "futures.npy"), "--k", "3"])
    err = capsys.readouterr().err
    assert rc == 2 and "ConstantVelocityProducer" in err and "--producer oracle" in err
    assert len(err.strip().splitlines()) == 1
    scenes = trajmem.data.read_scenes(tmp_path / "futures.npy")
    with pytest.raises(ConfigError, match="ConstantTurnRateProducer.*no"):
        trajmem.ConstantTurnRateProducer(trajmem.encoders.FourierEncoder()).produce(scenes)


def test_a_trajectory_npy_of_the_wrong_length_names_its_shape(tmp_path, capsys):
    np.save(tmp_path / "own_5.npy", np.zeros((10, 5, 3), np.float32))
    np.save(tmp_path / "ok.npy", trajmem.synth.trajectories(10))
    assert main(["build", str(tmp_path / "m.h5"), "--data", str(tmp_path / "ok.npy"), "--quiet"]) == 0
    capsys.readouterr()
    rc = main(["build", str(tmp_path / "m.h5"), "--data", str(tmp_path / "own_5.npy")])
    err = capsys.readouterr().err
    assert rc == 2 and "(10, 5, 3)" in err and "already holds" not in err  # the input before the output


# -- 3. coverage excludes own logs ---------------------------------------------------------
def test_coverage_excludes_the_query_own_log_by_default(tmp_path, capsys):
    path = tmp_path / "w.npz"
    trajmem.data.save_windows(path, trajmem.synth.generate(300, seed=42).windows())
    assert main(["build", str(tmp_path / "m.h5"), "--data", str(path), "--split", "all", "--quiet"]) == 0
    capsys.readouterr()
    args = ["coverage", str(tmp_path / "m.h5"), "--data", str(path), "--split", "all", "--json"]
    assert main(args) == 0
    row = json.loads(capsys.readouterr().out)["memories"][0]
    assert row["own_log_excluded"] and row["ade_mean"] > 0.0
    assert main([*args, "--no-exclude-own-log"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["memories"][0]["ade_mean"] == 0.0
    assert "lets them match themselves" in out.err


# -- 4. the sharded path -------------------------------------------------------------------
def test_a_sharded_cli_build_keeps_the_columns_excludes_and_warns_like_a_single_file(tmp_path, capsys):
    pytest.importorskip("zarr")
    path = tmp_path / "w.npz"
    trajmem.data.save_windows(path, trajmem.synth.generate(240, seed=42).windows())
    root = tmp_path / "sharded"
    single = tmp_path / "m.h5"
    build = ["--data", str(path), "--split", "all", "--quiet"]
    assert main(["build", str(single), *build]) == 0
    rc = main(["build", str(root), *build, "--dask", "local:1", "--shard-rows", "100"])
    assert rc == 0
    sm = trajmem.ShardedMemory.open(root)
    assert {"log", "source", "t"} <= set(sm.metadata_columns)
    assert re.match(r"ShardedMemory\(240 trajectories in 3 shards at .*, latent", repr(sm))
    capsys.readouterr()
    q = ["--data", str(path), "--split", "all", "--producer", "oracle", "--k", "5", "--json"]
    assert main(["search", str(root), *q]) == 0
    sharded = json.loads(capsys.readouterr().out)
    assert main(["search", str(single), *q]) == 0
    assert json.loads(capsys.readouterr().out) == sharded  # own logs excluded the same way
    assert all(s < 1.0 for row in sharded["scores"] for s in row[:1])
    assert main(["search", str(root), *q, "--no-exclude-own-log"]) == 0
    assert "queries come from logs in the memory" in capsys.readouterr().err
    assert main(["info", str(root), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["container"] == "sharded" and info["n"] == 240 and info["shards"] == 3
    assert main(["info", str(root)]) == 0 and "sharded: 3 zarr shards" in capsys.readouterr().out


def test_a_sharded_search_refuses_the_other_spelling_of_a_log(tmp_path):
    pytest.importorskip("zarr")
    import zarr

    s = trajmem.synth.generate(120, seed=42)
    src = tmp_path / "src.zarr"
    zarr.create_array(str(src), shape=s.future.shape, chunks=(60, 8, 3), dtype="float32")[:] = s.future
    enc = trajmem.encoders.FourierEncoder()
    trajmem.build_sharded(src, enc, tmp_path / "r", shard_rows=60, metadata={"log": s.log})
    sm = trajmem.ShardedMemory.open(tmp_path / "r")
    q = trajmem.OracleProducer(enc).produce(s.future[:3])
    res = sm.search(q, 4, exclude={"log": s.log[:3]})
    assert not np.isin(res.ids, np.flatnonzero(np.isin(s.log, s.log[:3]))).any()
    single = trajmem.TrajectoryMemory.build(s.future, enc, metadata={"log": s.log}, progress=False)
    one = single.search(q, 4, exclude={"log": s.log[:3]})
    np.testing.assert_array_equal(res.ids, one.ids)
    np.testing.assert_array_equal(res.scores, one.scores)
    np.testing.assert_array_equal(res.metadata["log"], one.metadata["log"])  # metadata comes along
    with pytest.raises(MetadataError, match="spelled"):
        sm.search(q, 4, exclude={"log": np.char.add("synth/", s.log[:3])})
    with pytest.warns(trajmem.ExclusionWarning):
        sm.search(q, 4, exclude={"log": np.full(3, "nowhere")})


# -- 5. FAISS with exclusions --------------------------------------------------------------
@pytest.mark.parametrize("factory", ["Flat", "IVF8,Flat", "HNSW16", "PCA16,IVF8,Flat"])
def test_faiss_with_exclusions_equals_exact_with_exclusions(factory):
    pytest.importorskip("faiss")
    s = trajmem.synth.generate(1500, seed=42)
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future, enc, metadata={"log": s.log}, progress=False)
    mem.add_index(f"faiss:{factory}")
    q = trajmem.OracleProducer(enc).produce(s.future[::50])
    ex = {"log": s.log[::50]}
    exact = mem.search(q, 20, exclude=ex)
    params = {"IVF8,Flat": trajmem.IVFParams(nprobe=8), "PCA16,IVF8,Flat": trajmem.IVFParams(nprobe=8),
              "HNSW16": trajmem.HNSWParams(ef_search=1500)}.get(factory)  # fmt: skip
    got = mem.search(q, 20, exclude=ex, index=f"faiss:{factory}", params=params)
    assert not (got.metadata["log"] == ex["log"][:, None]).any()
    if factory.startswith(("PCA", "HNSW")):  # approximate: equal wherever FAISS found the top-K
        assert trajmem.index.recall_at_k(got.ids, exact.ids) > 0.5
        same = [b for b in range(len(q)) if set(got.ids[b].tolist()) == set(exact.ids[b].tolist())]
        assert same
        np.testing.assert_array_equal(got.ids[same], exact.ids[same])
        np.testing.assert_array_equal(got.scores[same], exact.scores[same])
        return
    np.testing.assert_array_equal(got.ids, exact.ids)
    np.testing.assert_array_equal(got.scores, exact.scores)


# -- 6. own logs in ------------------------------------------------------------------------
def test_windows_from_an_own_log_round_trip_through_save_windows_and_build(tmp_path, capsys):
    t = np.arange(0, 30, 0.1)
    x, y = 10 * t, 2 * np.sin(0.2 * t)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    windows, skipped = trajmem.data.windows_from_log(t, x, y, yaw, log="drive-01", source="mycar")
    assert skipped == 0 and windows.past is not None and len(windows) == 48
    path = tmp_path / "mine.npz"
    trajmem.data.save_windows(path, windows)
    again = trajmem.data.load_windows(path)
    for name in ("future", "history", "speed", "past", "t"):
        np.testing.assert_allclose(getattr(again, name), getattr(windows, name), atol=1e-6)
    assert (again.log == windows.log).all() and (again.source == windows.source).all()
    assert main(["build", str(tmp_path / "m.h5"), "--data", str(path), "--split", "all", "--quiet"]) == 0
    mem = trajmem.TrajectoryMemory.load(tmp_path / "m.h5")
    assert len(mem) == len(windows) and set(mem.metadata["log"].tolist()) == {"drive-01"}
    with pytest.raises(ConfigError, match="no history"):
        trajmem.data.save_windows(path, trajmem.data.read_scenes(tmp_path / "mine.npz").__class__(
            **{**windows.__dict__, "has_history": False}))  # fmt: skip


def test_split_note_says_what_was_held_out(tmp_path, capsys):
    path = tmp_path / "w.npz"
    trajmem.data.save_windows(path, trajmem.synth.generate(400, seed=42).windows())
    assert main(["build", str(tmp_path / "m.h5"), "--data", str(path)]) == 0
    assert re.search(r"train split: 20 of 25 logs, 80 windows held out", capsys.readouterr().err)


# -- 7. wrong types through the public API -------------------------------------------------
def test_producers_and_split_refuse_wrong_types_by_name():
    enc = trajmem.encoders.FourierEncoder()
    s = trajmem.synth.generate(40, seed=42)
    mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    assert len(trajmem.OracleProducer(enc).produce(s.future)) == 40  # futures as an array
    with pytest.raises(ConfigError, match="RandomProducer draws keys from a memory.*FourierEncoder"):
        trajmem.RandomProducer(enc)
    with pytest.raises(ConfigError, match="MedoidProducer draws keys from a memory"):
        trajmem.MedoidProducer(enc)
    with pytest.raises(ConfigError, match="OracleProducer encodes a trajectory.*that is a memory"):
        trajmem.OracleProducer(mem)
    with pytest.raises(ConfigError, match="needs scenes with 'history'"):
        trajmem.ConstantVelocityProducer(enc).produce(s.future)
    w = s.windows()
    tr, te = trajmem.data.split_by_log(w)
    assert not set(w.log[tr].tolist()) & set(w.log[te].tolist())
    with pytest.raises(ConfigError, match="split_by_log needs Windows"):
        trajmem.data.split_by_log(s)


def test_reprs_are_one_line_and_short():
    enc = trajmem.encoders.FourierEncoder()
    s = trajmem.synth.generate(500, seed=42)
    mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    objs = [s, s.windows(), trajmem.OracleProducer(enc).produce(s), mem.add_index("flat")
            if False else mem.index("flat")]  # fmt: skip
    pytest.importorskip("sklearn")
    objs.append(mem.add_index("reduced", dim=8))
    for o in objs:
        text = repr(o)
        assert "\n" not in text and len(text) < 200, text


# -- 9. the extra a missing package names contains it ---------------------------------------
def test_every_named_extra_contains_the_missing_module():
    from trajmem.cli import build_parser as core_parser
    from trajmem.cli.common import DISTRIBUTION_OF, extra_hint, extras_with

    modules = ["torch", "safetensors", "sklearn", "matplotlib", "faiss", "shapely", "scipy",
               "transformers", "highway_env", "av2", "distributed", "fsspec"]  # fmt: skip
    core = list(core_parser()._subparsers._group_actions[0].choices)
    models_cmds = ["features", "train-intent", "label", "sim", "render", "train-selection"]
    for module in modules:
        dist = DISTRIBUTION_OF.get(module, module)
        for prog, cmds in (("trajmem", core), ("trajmem-models", models_cmds)):
            for cmd in cmds:
                extra = extra_hint(module, cmd, prog)
                assert extra is not None and extra in extras_with(dist), (module, prog, cmd, extra)
    assert extra_hint("shapely", "sim", "trajmem-models") == "sim"
    assert extra_hint("shapely", "label", "trajmem-models") == "models"
    # every require("module", "extra", ...) in the sources names an extra that holds the module
    root = Path(trajmem.__file__).resolve().parents[1]
    pattern = re.compile(r'require\(\s*"([\w.]+)",\s*"(\w+)"')
    for path in [*root.joinpath("trajmem").rglob("*.py"), *root.joinpath("trajmem_models").rglob("*.py")]:
        for module, extra in pattern.findall(path.read_text()):
            top = module.split(".")[0]
            assert extra in extras_with(DISTRIBUTION_OF.get(top, top)), (path.name, module, extra)


def test_a_hidden_package_is_named_with_its_extra(monkeypatch, capsys):
    from trajmem_models.cli import main as models_main

    monkeypatch.setitem(sys.modules, "highway_env", None)  # import highway_env -> ImportError
    rc = models_main(["sim", "--env", "highway", "--scenes", "1", "--out", "/tmp/none"])
    err = capsys.readouterr().err
    assert rc == 2 and "trajmem[sim]" in err, err


def test_a_bare_command_prints_help_and_defaults_appear_once(capsys):
    assert main([]) == 0
    assert "usage: trajmem" in capsys.readouterr().out
    from trajmem.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices
    for name, parser in sub.items():
        text = parser.format_help()
        assert "(default: None)" not in text, name
        assert not re.search(r"\(default[^)]*\)\s*\(default", text), name


def test_trajmem_debug_prints_the_traceback_of_every_error(tmp_path, capsys, monkeypatch):
    args = ["info", str(tmp_path / "missing.h5")]
    assert main(args) == 2
    assert "Traceback" not in capsys.readouterr().err
    monkeypatch.setenv("TRAJMEM_DEBUG", "1")
    assert main(args) == 2  # a TrajmemError: the traceback, then the one line
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("trajmem info: error:")
