"""Closed loop that can be compared: IDM at a learned planner's control period, episodes
summarised with intervals (collisions per km as a ratio of sums), the planner's safety filter
wired into the driver."""

from __future__ import annotations

import numpy as np
import pytest

from trajmem.errors import ConfigError
from trajmem_models.protocol import ratio_interval
from trajmem_models.sim.closed_loop import Episode
from trajmem_models.sim.episodes import summarize


def _episode(collisions: int, km: float, route: float | None = None) -> Episode:
    return Episode(env="merge", seed=1, driver="d", seconds=10.0, distance_m=1000.0 * km,
                   collisions=collisions, offroad_s=0.5 * collisions, uncomfortable_plans=0.1,
                   completed=1.0 - 0.5 * collisions, route_completion=route)  # fmt: skip


def test_collisions_per_km_is_a_ratio_of_sums_with_an_interval():
    eps = [_episode(1, 0.1), *[_episode(0, 0.3) for _ in range(9)]]  # one short crash in 2.8 km
    out = summarize(eps)
    rate = out["collisions_per_km"]
    assert rate.mean == pytest.approx(1 / 2.8)  # not the mean of per-episode rates (1.0)
    assert rate.lo <= rate.mean <= rate.hi and rate.lo == 0.0  # resamples without the crash
    assert out["collided"].mean == pytest.approx(0.1)
    assert out["offroad_s"].mean == pytest.approx(0.05)
    assert out["route_completion"] is None  # no episode had a route
    assert summarize(eps) == out  # seeded: the same intervals every time
    with_route = summarize([_episode(0, 0.2, 0.4), _episode(0, 0.2, 0.8), _episode(0, 0.2)])
    assert with_route["route_completion"].mean == pytest.approx(0.6)
    assert with_route["route_completion"].scenes == 2


def test_bad_inputs_to_the_summaries_are_named():
    with pytest.raises(ConfigError, match="at least one episode"):
        summarize([])
    with pytest.raises(ConfigError, match="positive sum"):
        ratio_interval([1, 0], [0.0, 0.0])
    with pytest.raises(ConfigError, match="non-finite"):
        ratio_interval([1, np.nan], [1.0, 1.0])


def test_idm_decides_at_the_control_period_it_is_given(monkeypatch):
    pytest.importorskip("highway_env", reason="closed loop needs highway-env (the models extra)")
    from highway_env.vehicle.behavior import IDMVehicle

    from trajmem_models.sim.closed_loop import drive

    calls: dict[int, int] = {}
    act = IDMVehicle.act

    def counting(self, *args, **kwargs):
        calls[id(self)] = calls.get(id(self), 0) + 1
        return act(self, *args, **kwargs)

    monkeypatch.setattr(IDMVehicle, "act", counting)
    native = drive("highway", 3, "idm", duration_s=2.0)
    assert min(calls.values()) == max(calls.values()) == 20  # every vehicle, every 0.1 s step
    calls.clear()
    held = drive("highway", 3, "idm", duration_s=2.0, idm_period_s=0.5)
    assert sorted(set(calls.values())) == [4, 20]  # the ego every 0.5 s, the others every step
    assert held.distance_m > 0 and native.distance_m > 0
    for bad in (0.05, 0.25, "0.5", float("nan")):
        with pytest.raises(ConfigError, match="idm_period_s"):
            drive("highway", 3, "idm", duration_s=1.0, idm_period_s=bad)
    with pytest.raises(ConfigError, match="not 'idm'"):
        drive("highway", 3, lambda h, v: np.zeros((8, 3)), duration_s=1.0, idm_period_s=0.5)
    with pytest.raises(ConfigError, match="only driver named by a string"):
        drive("highway", 3, "mobil", duration_s=1.0)


def test_a_safety_driver_needs_a_safety_filter_gate():
    from types import SimpleNamespace

    from trajmem_models.safety import SafetyFilter
    from trajmem_models.sim.closed_loop import SceneRetrievalDriver

    with pytest.raises(ConfigError, match="SafetyFilter"):
        SceneRetrievalDriver(SimpleNamespace(gate=None), object(), safety=True)
    assert SceneRetrievalDriver(SimpleNamespace(gate=SafetyFilter()), object(), safety=True).safety


def test_a_driver_without_scene_tokens_refuses_a_planner_that_reads_them():
    """scene_encoder=None is for a planner that reads no scene tokens; a scorer or a learned
    gate behind the safety filter would read tokens that are not there."""
    from types import SimpleNamespace

    from trajmem_models.safety import SafetyFilter
    from trajmem_models.sim.closed_loop import SceneRetrievalDriver

    with pytest.raises(ConfigError, match="scorer"):
        SceneRetrievalDriver(SimpleNamespace(gate=SafetyFilter(), scorer=object()), None, safety=True)
    with pytest.raises(ConfigError, match="learned gate"):
        SceneRetrievalDriver(SimpleNamespace(gate=SafetyFilter(object()), scorer=None), None, safety=True)
    with pytest.raises(ConfigError, match="learned gate"):
        SceneRetrievalDriver(SimpleNamespace(gate=object(), scorer=None), None)
    assert SceneRetrievalDriver(SimpleNamespace(gate=SafetyFilter(), scorer=None), None, safety=True).safety


def test_training_windows_take_the_route_command_closed_loop_drives_with():
    pytest.importorskip("highway_env", reason="simulated scenes need highway-env (the models extra)")
    from trajmem_models.labels.job import SceneWindows, command_of
    from trajmem_models.sim import simulate_scene

    scene = simulate_scene("roundabout", 3, duration_s=8.0)
    route = np.asarray(scene.meta["route_command"])
    assert route.shape == (scene.n_steps,) and set(route.tolist()) <= {0, 1, 2}
    assert (route != 1).any()  # a roundabout's route turns
    times = scene.eligible_times()
    np.testing.assert_array_equal(SceneWindows(scene, times).command, route[times])
    scene.meta.pop("route_command")  # a log without a route (nuScenes): the rule on the logged future
    w = SceneWindows(scene, times)
    np.testing.assert_array_equal(w.command, [command_of(f) for f in w.future])


def test_the_safety_benchmark_drives_both_fallbacks_against_idm(tmp_path):
    """benchmarks/bench_safety_closed_loop.py at toy size (a memory of one training scene on a
    training road, one short episode on a test road): a row per driver, both fallbacks and
    IDM/MOBIL among them, and the JSON with the episodes it drove."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("highway_env")
    pytest.importorskip("shapely")
    from tests.conftest import REPO

    out = tmp_path / "safety.json"
    args = "--envs highway --episodes 1 --train 1 --k 20 --duration 2 --roads"
    cmd = [
        sys.executable,
        str(REPO / "benchmarks" / "bench_safety_closed_loop.py"),
        *args.split(),
        "--out",
        str(out),
    ]
    env = {**os.environ, "TRAJMEM_CACHE": str(tmp_path / "cache"), "TQDM_DISABLE": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(out.read_text())
    drivers = [r["driver"] for r in got["rows"]]
    assert drivers[0].startswith("IDM/MOBIL") and len(drivers) == 4
    assert {
        f"constant-velocity retrieval + safety filter, {f} fallback, K=20, 0.1 s"
        for f in ("least-risk", "brake")
    } <= set(drivers)
    ((env_, seed, road),) = got["episodes"]
    assert env_ == "highway" and road is not None and all(r["episodes"] == 1 for r in got["rows"])


def test_an_episode_counts_the_plans_its_fallback_decided():
    """A gate that rejects every candidate hands every plan to the fallback: the episode says so
    (1.0); a planner without a gate never falls back (0.0); IDM reports no plan (None)."""
    pytest.importorskip("highway_env", reason="simulated scenes need highway-env (the models extra)")
    import trajmem
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.sim import simulate_scene
    from trajmem_models.sim.closed_loop import RetrievalDriver, drive

    class RejectAll:
        def failure_probability(self, candidates, context):
            return np.ones(candidates.ids.shape)

    sc = simulate_scene("highway", 1, duration_s=8.0)
    fut = np.stack([sc.window(int(t))[1] for t in sc.eligible_times()])
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(fut, enc, progress=False)
    cv = trajmem.ConstantVelocityProducer(enc)
    gated = RetrievalPlanner(cv, mem, k=5, gate=RejectAll(), fallback="least_risk", exclude_column=None)
    driver = RetrievalDriver(gated, lambda h, v: "context")
    rejecting = drive("highway", 3, driver, duration_s=1.0, replan_s=0.5)
    plain = drive("highway", 3, RetrievalDriver(RetrievalPlanner(cv, mem, k=5, exclude_column=None)),
                  duration_s=1.0, replan_s=0.5)  # fmt: skip
    idm = drive("highway", 3, "idm", duration_s=1.0)
    assert (rejecting.fallback_plans, plain.fallback_plans, idm.fallback_plans) == (1.0, 0.0, None)
    assert rejecting.as_dict()["fallback_plans"] == 1.0
    out = summarize([rejecting, plain, idm])
    assert out["fallback_plans"].mean == pytest.approx(0.5) and out["fallback_plans"].scenes == 2
    assert summarize([idm])["fallback_plans"] is None
