"""The evaluation protocol: three splits by seed, statistics over scenes, cross-fitting,
choices on validation; and selection models whose scores do not depend on the candidate set."""

import numpy as np
import pytest

from trajmem.errors import ConfigError, ShapeError
from trajmem_models.protocol import (
    bootstrap_interval,
    choose_on_validation,
    cross_fit,
    cross_fit_folds,
    out_of_fold,
    paired_difference,
    scene_means,
)
from trajmem_models.sim import split_seeds
from trajmem_models.sim.highway import split_of


def test_three_splits_are_disjoint_deterministic_and_keep_the_test_seeds():
    three = split_seeds(40, 16, n_validation=16)
    assert three == split_seeds(40, 16, n_validation=16)
    for env in {e for e, _ in three}:
        tr, va, te = (set(three[(env, w)]) for w in ("train", "validation", "test"))
        assert not (tr & va or tr & te or va & te)
        assert all(
            split_of(s, validation=True) == w
            for w, ss in (("train", tr), ("validation", va), ("test", te))
            for s in ss
        )
        two = split_seeds(40, 16)
        assert set(two[(env, "test")]) == te  # the test seeds are the same with or without validation
        assert all(split_of(s) == "train" for s in va) and (env, "validation") not in two
    later = split_seeds(40, 16, n_validation=16, test_start=1000)
    for env in {e for e, _ in later}:
        assert min(later[(env, "test")]) >= 1000 and all(s % 8 == 0 for s in later[(env, "test")])
        assert later[(env, "train")] == three[(env, "train")]
    with pytest.raises(ConfigError, match="test_start"):
        split_seeds(4, 4, test_start=0)


def test_scene_means_and_intervals():
    vals = np.array([1.0, 3.0, 10.0, 0.0, 0.0])
    scenes = np.array(["b", "b", "a", "c", "c"])
    names, m = scene_means(vals, scenes)
    assert names.tolist() == ["a", "b", "c"] and m.tolist() == [10.0, 2.0, 0.0]
    iv = bootstrap_interval(vals, scenes)
    assert iv.mean == pytest.approx(4.0) and iv.lo <= iv.mean <= iv.hi and iv.scenes == 3
    assert bootstrap_interval(vals, scenes) == iv  # seeded
    with pytest.raises(ShapeError, match="name every value"):
        scene_means(vals, scenes[:2])
    with pytest.raises(ConfigError, match="non-finite"):
        bootstrap_interval([1.0, np.nan], ["a", "b"])


def test_a_paired_interval_is_narrower_than_the_unpaired_ones_and_signs_right():
    rng = np.random.default_rng(42)
    scenes = np.repeat(np.arange(200), 3)
    hard = rng.normal(0, 1, 200)[scenes]  # scene difficulty, shared by both methods
    a = hard + rng.normal(0, 0.1, len(scenes)) + 0.05
    b = hard + rng.normal(0, 0.1, len(scenes))
    d = paired_difference(a, b, scenes)
    ia, ib = bootstrap_interval(a, scenes), bootstrap_interval(b, scenes)
    assert ia.lo < ib.hi and ib.lo < ia.hi  # the unpaired intervals overlap
    assert 0 < d.lo < 0.05 < d.hi and d.p_le_0 == 0.0  # the paired one resolves the +0.05
    assert d.mean == pytest.approx(np.mean(a - b))
    flip = paired_difference(b, a, scenes)
    assert flip.mean == pytest.approx(-d.mean) and flip.p_le_0 == 1.0
    with pytest.raises(ShapeError, match="same scene times"):
        paired_difference(a, b[:-1], scenes)


def test_cross_fitted_outputs_never_come_from_a_model_that_trained_on_their_scene():
    scenes = [f"s{i}" for i in range(23)]
    folds = cross_fit_folds(scenes, 4)
    assert folds == cross_fit_folds(scenes, 4) and set(folds) == set(scenes)
    sizes = np.bincount(list(folds.values()))
    assert sizes.max() - sizes.min() <= 1
    assert set(out_of_fold(folds, 0)) == {s for s in scenes if folds[s] != 0}

    def fit(names):
        return frozenset(names)  # a "model" that remembers what it trained on

    def apply(model, name):
        assert name not in model
        return len(model)

    out = cross_fit(scenes, folds, fit, apply)
    assert set(out) == set(scenes) and all(v == len(scenes) - sizes[folds[s]] for s, v in out.items())
    with pytest.raises(ConfigError, match="n_folds"):
        cross_fit_folds(scenes, 1)
    with pytest.raises(ConfigError, match="cannot fill"):
        cross_fit_folds(scenes[:2], 3)
    with pytest.raises(ConfigError, match="has no fold"):
        cross_fit(["s0", "new"], folds, fit, apply)


def test_choose_on_validation_takes_the_best_and_the_first_of_ties():
    c = choose_on_validation([0.2, 0.4, 0.6, 0.8], lambda t: -abs(t - 0.55))
    assert c.setting == 0.6 and len(c.grid) == 4
    assert choose_on_validation(["default", "other"], lambda s: 1.0).setting == "default"
    with pytest.raises(ConfigError, match="no settings"):
        choose_on_validation([], lambda s: 0.0)
    with pytest.raises(ConfigError, match="validation score"):
        choose_on_validation([1], lambda s: float("nan"))


def test_a_tiny_run_of_the_selection_protocol_writes_its_json(tmp_path):
    """benchmarks/bench_selection.py end to end at toy size on procedural roads (two training
    scenes, one validation and one test scene per environment, each on a road of its split;
    one more test scene on a training road): the JSON carries the command, commit, seeds and
    every validation grid, the test seeds (traffic and road) are disjoint from the training and
    validation ones, each K is a row, the same-roads table is there, the chosen planner is saved
    and loads, and its closed-loop rows (one short episode) include the safety filter's."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("torch")
    pytest.importorskip("highway_env")
    from tests.conftest import REPO
    from trajmem_models.scorer.fused import load_selection

    out = tmp_path / "sel.json"
    script = str(REPO / "benchmarks" / "bench_selection.py")
    args = "--train 8 --validation 4 --test 4 --test-seeds 50 --keys fourier --epochs 1 --duration 8 --k 30"
    args += (
        " --train-candidates 8 --label-stride 10 --stride 5 --selection-steps 4 --roads --same-roads-test 4"
    )
    args += " --closed-loop 1 --closed-loop-envs highway --closed-loop-duration 2 --replan 0.5"
    cmd = [sys.executable, script, *args.split(), "--out", str(out)]
    env = {**os.environ, "TRAJMEM_CACHE": str(tmp_path / "cache"), "TQDM_DISABLE": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(out.read_text())
    assert got["provenance"]["git"] and got["provenance"]["command"][-1] == str(out)
    pairs = {w: [tuple(p) for k, v in got["seeds"].items() if k.endswith("/" + w) for p in v]
             for w in ("train", "validation", "test", "test-same-roads")}  # fmt: skip
    traffic = {w: {s for s, _ in v} for w, v in pairs.items()}
    roads = {w: {r for _, r in v} for w, v in pairs.items()}
    assert min(traffic["test"]) >= 50 and not (traffic["test"] & (traffic["train"] | traffic["validation"]))
    assert not traffic["train"] & traffic["validation"]
    assert (
        not roads["test"] & (roads["train"] | roads["validation"])
        and not roads["train"] & roads["validation"]
    )
    assert roads["test-same-roads"] <= roads["train"]  # held-out traffic on the training roads
    rows = {r["row"] for r in got["test"]}
    k = got["k"]
    assert {f"cross-fit: full planner, K={kk}" for kk in (1, 10, k)} <= rows
    assert {f"paper: full planner, K={k}", "intent, K=1", f"oracle-best, K={k}", "logged driver"} <= rows
    assert {r["row"] for r in got["test-same-roads table"]} == rows
    assert got["validation"]["tau"]["chosen"] in [t for t, _ in got["validation"]["tau"]["grid"]]
    _, _, tau = load_selection(os.path.join(got["planner"], "selection-geometry"))
    assert tau == got["validation"]["geometry tau"]["chosen"]
    drivers = {r["driver"] for r in got["closed_loop"]}
    assert f"cross-fit + geometry: full planner + safety filter, brake fallback, K={k}, 0.5 s" in drivers
    assert "IDM/MOBIL (highway-env), 0.5 s" in drivers and all(r["episodes"] == 1 for r in got["closed_loop"])
    safety = next(r for r in got["closed_loop"] if "safety filter" in r["driver"])
    assert 0.0 <= safety["fallback_plans"] <= 1.0  # the share of plans its fallback decided
    # the saved planner, driven apart from the training (bench_planner_closed_loop.py), drives the
    # same episode as the planner the run drove: the memory is rebuilt, the models loaded
    again = tmp_path / "again.json"
    script = str(REPO / "benchmarks" / "bench_planner_closed_loop.py")
    args = f"--run {out} --episodes 1 --envs highway --duration 2 --replan 0.5 --drivers full safety"
    args += " --workers 1"
    done = subprocess.run([sys.executable, script, *args.split(), "--out", str(again)],
                          capture_output=True, text=True, env=env, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    rerun = {r["driver"]: r for r in json.loads(again.read_text())["rows"]}
    assert set(rerun) == {
        f"cross-fit + geometry: full planner, K={k}, 0.5 s",
        f"cross-fit + geometry: full planner + safety filter, brake fallback, K={k}, 0.5 s",
        "IDM/MOBIL (highway-env), 0.5 s",
        "IDM/MOBIL (highway-env), native 0.1 s",
    }
    for r in got["closed_loop"]:
        if r["driver"] in rerun:
            assert rerun[r["driver"]] == r, r["driver"]
    nuscenes = REPO.parent / "shared" / "data" / "scenes_nuscenes_mini"
    if nuscenes.is_dir():  # the same saved planner on the real nuScenes scenes (open loop)
        moved = tmp_path / "transfer.json"
        cmd = [sys.executable, str(REPO / "benchmarks" / "bench_planner_open_loop.py"), "--run", str(out),
               "--stride", "60", "--workers", "1", "--out", str(moved)]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        t = json.loads(moved.read_text())
        names = {r["row"] for r in t["table"]}
        assert {"constant velocity, K=1", "intent, K=1", f"oracle-best, K={k}", "logged driver"} <= names
        assert f"cross-fit + geometry: full planner, K={k}" in names and len(t["scenes"]) == 7
        best = {r["row"]: r["PDMS"] for r in t["table"]}
        assert best[f"oracle-best, K={k}"] >= best[f"cross-fit + geometry: full planner, K={k}"]
    # on the run's own test scenes, one candidate per query: intent@1 and constant velocity as
    # the run measured them, and their paired difference
    again = tmp_path / "test_k1.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "bench_planner_open_loop.py"), "--run", str(out),
           "--split", "test", "--k", "1", "--workers", "1", "--out", str(again)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    t = json.loads(again.read_text())
    ran = {r["row"]: r for r in got["test"]}
    mine = {r["row"]: r for r in t["table"]}
    assert set(mine) == {"constant velocity, K=1", "intent, K=1", "logged driver"}
    for name in mine:
        assert mine[name]["PDMS"] == pytest.approx(ran[name]["PDMS"], abs=1e-9), name
    d = t["differences"]["intent@1 - constant velocity"]
    assert d["mean"] == pytest.approx(ran["intent, K=1"]["PDMS"] - ran["constant velocity, K=1"]["PDMS"])
    bad = subprocess.run([sys.executable, script, "--run", str(tmp_path / "none.json")],
                         capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
    assert bad.returncode != 0 and "is not the JSON of a bench_selection.py run" in bad.stderr


def test_rows_on_a_share_of_the_test_scenes_keep_their_own_scenes(monkeypatch):
    """bench_selection's ``--producer-scenes``: a balanced share (the first scenes of every
    environment), and a row recorded on it is bootstrapped over its own scenes, not the test
    set's."""
    from types import SimpleNamespace

    from tests.conftest import REPO

    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from stages import selection as sel

    scenes = [SimpleNamespace(name=f"{env}-{s:06d}") for env in ("highway", "merge") for s in range(1, 4)]
    share = sel.balanced(scenes, 4)
    assert [sc.name for sc in share] == ["highway-000001", "highway-000002", "merge-000001", "merge-000002"]
    assert sel.balanced(scenes, None) is scenes and sel.balanced(scenes, 100) == scenes

    def items(scs: list) -> list[dict]:
        labels = {f: np.tile([0.0, 1.0], (2, 1)) for f in sel.SUB}
        return [{"scene": sc, "times": np.arange(2), "labels": labels} for sc in scs]

    rows = sel.Rows(items(scenes))
    rows.record("all, best", [np.ones(2, int)] * len(scenes), lambda i: i)
    rows.record("share, worst", [np.zeros(2, int)] * len(share), lambda i: i, items(share))
    assert len(rows.scenes_of("share, worst")) == 4 * 2 and len(rows.scenes_of("all, best")) == 6 * 2
    got = {r["row"]: r["PDMS"] for r in sel.table(rows)}
    assert got == {"all, best": 100.0, "share, worst": 0.0}
    # a row on all scenes, paired with the share's at its scene times (in the share's order)
    rows.per_row["all, best"]["pdms"] = np.arange(12.0)  # scene i's times: 2i, 2i + 1
    rows.scenes["share, reversed"] = rows.scenes_of("share, worst")[::-1]
    rows.per_row["share, reversed"] = rows.per_row["share, worst"]
    np.testing.assert_array_equal(rows.aligned("all, best", "share, worst")["pdms"], [0, 1, 2, 3, 6, 7, 8, 9])
    np.testing.assert_array_equal(
        rows.aligned("all, best", "share, reversed")["pdms"], [8, 9, 6, 7, 2, 3, 0, 1]
    )
    rows.scenes["one time short"] = rows.scene_of[:-1]
    with pytest.raises(ValueError, match="other times"):
        rows.aligned("all, best", "one time short")


def test_a_seed_without_a_scene_is_skipped_by_name(monkeypatch, tmp_path):
    """A seed whose scene highway-env cannot give (every vehicle crashed: UnusableSceneError)
    is skipped by the benchmarks' scene stage, by name, instead of failing the run."""
    pytest.importorskip("highway_env")
    import trajmem_models.sim as sim
    from tests.conftest import REPO
    from trajmem_models.sim.highway import UnusableSceneError

    made = sim.generate_scenes

    def generate(env, n, *, seed, **kw):
        if seed == 9:
            raise UnusableSceneError(f"{env} seed {seed}: no vehicle drove the whole scene without a crash")
        return made(env, n, seed=seed, **kw)

    monkeypatch.setenv("TRAJMEM_CACHE", str(tmp_path))
    monkeypatch.setattr(sim, "generate_scenes", generate)
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from stages.scenes import _gen

    got = _gen(("merge", [(9, None), (1, None)], 2.0))
    assert got[0] is None and got[1] is not None and got[1].endswith("scene-merge-000001.npz")
