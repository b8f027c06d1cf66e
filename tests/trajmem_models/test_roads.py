"""Procedural roads: deterministic per road seed, valid highway-env networks, splits by road seed,
scenes on new roads that export and label, closed loop on them."""

import json

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="procedural roads need the sim extra (highway-env)")
shapely = pytest.importorskip("shapely")

from trajmem.errors import ConfigError  # noqa: E402
from trajmem_models.labels import PDMEvaluator  # noqa: E402
from trajmem_models.sim import generate_scenes, simulate_scene  # noqa: E402
from trajmem_models.sim.roads import ROAD_ENVS, highway_network, road_params, road_split_of  # noqa: E402


def test_road_parameters_are_deterministic_per_seed_and_within_their_ranges():
    for env in ROAD_ENVS:
        assert road_params(env, 5) == road_params(env, 5)
        assert road_params(env, 5) != road_params(env, 6)
        json.dumps(road_params(env, 5))  # recorded in the scene's meta
    for seed in range(40):
        h = road_params("highway", seed)
        assert 2 <= h["lanes"] <= 5 and 3.0 <= h["lane_width"] <= 4.0
        assert all(s["radius"] >= 150 for s in h["sections"] if s["kind"] == "arc")
        assert 15 <= road_params("roundabout", seed)["roundabout_radius"] <= 32
        assert 3.0 <= road_params("intersection", seed)["lane_width"] <= 4.0
    with pytest.raises(ConfigError, match="no procedural roads"):
        road_params("parking", 1)
    with pytest.raises(ConfigError, match="road_seed"):
        road_params("merge", -1)


def test_road_splits_are_disjoint_and_keep_test_seeds():
    splits = {s: road_split_of(s) for s in range(64)}
    assert {w for w in splits.values()} == {"train", "validation", "test"}
    assert all(splits[s] == "test" for s in range(0, 64, 8)) and all(
        splits[s] == "validation" for s in range(4, 64, 8)
    )


def test_road_seeds_of_each_split_are_disjoint_and_the_benchmark_keeps_new_roads_new():
    from trajmem_models.sim.roads import road_seeds

    got = {w: road_seeds(w, 40) for w in ("train", "validation", "test")}
    assert all(len(v) == 40 == len(set(v)) for v in got.values())
    assert not set(got["train"]) & set(got["test"]) and not set(got["validation"]) & set(got["test"])
    assert all(road_split_of(s) == w for w, v in got.items() for s in v)
    assert road_seeds("test", 3, start=9) == [16, 24, 32]
    with pytest.raises(ConfigError, match="split"):
        road_seeds("holdout", 3)
    with pytest.raises(ConfigError, match="start"):
        road_seeds("test", 3, start=0)


@pytest.mark.parametrize("seed", [1, 2, 3, 11])
def test_the_highway_network_is_connected_and_continuous(seed):
    p = road_params("highway", seed)
    net = highway_network(p)
    nodes = [f"s{k}" for k in range(len(p["sections"]) + 2)]
    for a, b, c in zip(nodes, nodes[1:], nodes[2:]):
        for i in range(p["lanes"]):
            here, nxt = net.get_lane((a, b, i)), net.get_lane((b, c, i))
            np.testing.assert_allclose(here.position(here.length, 0), nxt.position(0, 0), atol=1e-6)
            dh = np.angle(np.exp(1j * (here.heading_at(here.length) - nxt.heading_at(0))))
            assert abs(dh) < 1e-9  # lanes run on in the same direction
            assert abs(here.width_at(0) - p["lane_width"]) < 1e-9
    for k in range(len(nodes) - 1):  # neighbouring lanes one lane width apart
        l0, l1 = net.get_lane((nodes[k], nodes[k + 1], 0)), net.get_lane((nodes[k], nodes[k + 1], 1))
        assert (
            abs(
                np.linalg.norm(
                    l0.position(5.0, 0) - l1.position(l1.local_coordinates(l0.position(5.0, 0))[0], 0)
                )
                - p["lane_width"]
            )
            < 1e-6
        )


@pytest.mark.parametrize("env", ROAD_ENVS)
def test_a_scene_on_a_new_road_exports_and_its_logged_driver_labels_clean(env, tmp_path):
    sc = simulate_scene(env, 3, duration_s=8.0, road_seed=13)
    assert sc.name == f"{env}-r000013-000003" and sc.meta["road_seed"] == 13
    assert sc.meta["road"] == road_params(env, 13)
    area = sc.drivable_area
    for lane in sc.lanes:  # the drivable area covers every lane near the traffic
        assert area.buffer(1e-6).covers(shapely.LineString(lane)), env
    other = simulate_scene(env, 3, duration_s=8.0, road_seed=14)
    assert not all(np.array_equal(a, b) for a, b in zip(sc.lanes, other.lanes))  # another road
    ev = PDMEvaluator([sc])
    for t in sc.eligible_times()[::10]:
        lab = ev.label_one(sc, int(t), sc.window(int(t))[1][None])
        assert lab["nc"][0] == 1 and lab["dac"][0] == 1, (env, int(t))
    if env == "merge":  # cached under its road
        path = generate_scenes(env, 1, seed=3, out=tmp_path, duration_s=8.0, progress=False, road_seed=13)[0]
        assert path.name == "scene-merge-r000013-000003.npz"


def test_one_closed_loop_episode_on_a_new_road_at_a_tenth_of_a_second():
    from trajmem_models.sim.closed_loop import drive

    def brake_gently(history, speed):  # a fixed plan: straight ahead, slowing down
        t = np.arange(1, 9) * 0.5
        x = speed * t - 0.25 * t**2
        return np.stack([np.maximum.accumulate(np.maximum(x, 0)), np.zeros(8), np.zeros(8)], 1)

    ep = drive("highway", 4, brake_gently, duration_s=2.0, replan_s=0.1, road_seed=13, name="brake")
    assert ep.driver == "brake" and 0 < ep.seconds <= 2.0 and ep.distance_m > 5
    ref = drive("highway", 4, "idm", duration_s=2.0, replan_s=0.1, road_seed=13)
    assert ref.distance_m > 5


def test_an_exit_goes_on_straight_instead_of_turning_round_onto_the_approach():
    """An intersection's exit ends where the opposite approach starts: highway-env's drivers took
    that approach at the end (a U-turn across the map's edge, outside the drivable area). Every
    exit now goes on straight, and a driver at its end takes the straight on; the logged driver
    of a scene that made that U-turn passes DAC at its last eligible time."""
    from trajmem_models.sim.highway import config_for, make_environment

    genv, _ = make_environment(config_for("intersection", 4), road_seed=32)
    net = genv.unwrapped.road.network
    exits = [(a, b) for a, tos in net.graph.items() for b in tos if a.startswith("il")]
    assert len(exits) == 4
    for a, b in exits:
        lane = net.get_lane((a, b, 0))
        end = lane.position(lane.length, 0.0)
        nxt = net.next_lane((a, b, 0), position=end)
        assert nxt[1] == f"{b}:away-from-{a}"
        np.testing.assert_allclose(net.get_lane(nxt).position(0.0, 0.0), end, atol=1e-9)
    sc = simulate_scene("intersection", 4, duration_s=12.0, road_seed=32)
    t = int(sc.eligible_times()[-1])
    lab = PDMEvaluator([sc]).label_one(sc, t, sc.window(t)[1][None])
    assert lab["dac"][0] == 1
