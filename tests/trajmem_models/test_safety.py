"""The safety filter rejects a candidate driven into a stopped vehicle and keeps one that
brakes behind it; as a Gate it makes select choose the safe one."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("shapely", reason="the labels need the models extra (shapely)")

import trajmem  # noqa: E402
from trajmem.errors import ConfigError  # noqa: E402
from trajmem_models.safety import SafetyContext, SafetyFilter, colliding, first_contact, forecast  # noqa: E402

T = 0.5 * np.arange(1, 9)


def _straight(x: np.ndarray) -> np.ndarray:
    return np.stack([x, np.zeros(8), np.zeros(8)], -1)


def test_a_candidate_into_a_stopped_vehicle_is_rejected_and_braking_behind_it_is_kept():
    stopped = np.array([[32.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9]])  # a car standing 32 m ahead
    cruise = _straight(10.0 * T)  # 10 m/s on: reaches it before 3 s
    brake = _straight(10.0 * T - 1.25 * T**2)  # 2.5 m/s² to a stop at 20 m, about 6 m before it
    aside = np.stack([10.0 * T, np.full(8, 4.0), np.zeros(8)], -1)  # the next lane over
    got = colliding(np.stack([cruise, brake, aside]), stopped, speed=10.0)
    assert got.tolist() == [True, False, False]
    oncoming = np.array([[60.0, 0.0, np.pi, -10.0, 0.0, 4.5, 1.9]])  # moving toward the ego
    assert colliding(np.stack([brake]), oncoming, speed=10.0).tolist() == [True]
    assert not colliding(np.stack([cruise]), np.zeros((0, 7)), speed=10.0).any()


def test_forecasts_move_at_constant_velocity():
    fc = forecast(np.array([[0.0, 1.0, 0.3, 2.0, -1.0, 4.0, 2.0]]), 11)
    np.testing.assert_allclose(fc[10, 0, :2], [2.0, 0.0])
    np.testing.assert_allclose(fc[:, 0, 2:], np.tile([0.3, 2.0, -1.0, 4.0, 2.0], (11, 1)))


def test_the_filter_as_a_gate_makes_select_choose_the_safe_candidate():
    cands = np.stack([_straight(10.0 * T), _straight(10.0 * T - 1.25 * T**2)])
    res = trajmem.SearchResult(
        ids=np.array([[0, 1]]),
        scores=np.array([[0.9, 0.8]], np.float32),
        trajectories=cands[None].astype(np.float32),
        rows=np.array([[0, 1]]),
        fingerprint="sha256:x",
    )
    ctx = SafetyContext(speed=np.array([10.0]), agents=[np.array([[32.0, 0, 0, 0, 0, 4.5, 1.9]])])
    p = SafetyFilter().failure_probability(res, ctx)
    assert 0.99 <= p[0, 0] < 1.0 and p[0, 1] == 0.0  # colliding: at least 0.99; safe: 0
    assert trajmem.select(res, failure_probability=p, tau=0.5).index.tolist() == [1]
    assert trajmem.select(res).index.tolist() == [0]  # without it: the retrieval's first


def test_scene_agents_are_the_live_agents_in_the_ego_frame():
    from trajmem_models.safety import scene_agents
    from trajmem_models.scene.scene import Scene
    from trajmem_models.scene.vehicle import PACIFICA

    n = 3
    ego = np.zeros((n, 7))
    ego[:, 2] = np.pi / 2  # heading north
    ego[:, 4] = 5.0  # moving north at 5 m/s
    ego[:, 5:] = PACIFICA.length, PACIFICA.width
    agents = np.full((2, n, 7), np.nan)
    agents[0] = [0.0, 20.0, np.pi / 2, 0.0, 8.0, 4.5, 1.9]  # 20 m north of the ego's centre, faster
    agents[1, 0] = [3.0, 0.0, 0.0, 0.0, 0.0, 4.0, 2.0]  # seen only at t = 0
    scene = Scene(
        name="s", ts=0.1 * np.arange(n), ego=ego, agents=agents, agent_type=np.array(["car", "car"]),
        lanes=[np.array([[0.0, -50.0], [0.0, 50.0]])],
        lane_polygons=[np.array([[-2.0, -50.0], [2.0, -50.0], [2.0, 50.0], [-2.0, 50.0]])], boundaries=[],
    )  # fmt: skip
    live = scene_agents(scene, 1)
    assert live.shape == (1, 7)  # the agent not observed at t = 1 is left out
    ahead = 20.0 + PACIFICA.rear_axle_to_center  # measured from the rear axle
    np.testing.assert_allclose(live[0], [ahead, 0.0, 0.0, 8.0, 0.0, 4.5, 1.9], atol=1e-9)
    assert scene_agents(scene, 0).shape == (2, 7)
    with pytest.raises(ConfigError, match="time index"):
        scene_agents(scene, 3)


def test_where_every_candidate_collides_the_latest_contact_is_the_least_risk():
    """Two candidates that both reach a car standing 32 m ahead, one at 10 m/s and one braking
    gently: the filter rates the later first contact lower (both at least 0.99, so both are
    rejected), and select's least-risk fallback takes it where the paper's takes the score."""
    stopped = np.array([[32.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9]])
    cruise, gentle = _straight(10.0 * T), _straight(10.0 * T - 0.3 * T**2)
    t = first_contact(np.stack([cruise, gentle, _straight(10.0 * T - 1.25 * T**2)]), stopped, speed=10.0)
    assert 2.0 < t[0] < t[1] < 4.0 and np.isinf(t[2])  # the hard brake stops short of it
    res = trajmem.SearchResult(
        ids=np.array([[0, 1]]),
        scores=np.array([[0.9, 0.8]], np.float32),
        trajectories=np.stack([cruise, gentle])[None].astype(np.float32),
        rows=np.array([[0, 1]]),
        fingerprint="sha256:x",
    )
    ctx = SafetyContext(speed=np.array([10.0]), agents=[stopped])
    p = SafetyFilter().failure_probability(res, ctx)
    assert 0.99 <= p[0, 1] < p[0, 0] <= 1.0
    assert trajmem.select(res, failure_probability=p, tau=0.6, fallback="least_risk").index.tolist() == [1]
    assert trajmem.select(res, failure_probability=p, tau=0.6).index.tolist() == [0]  # the paper's fallback


def test_the_planner_takes_a_fallback_by_name():
    from trajmem_models.planner import RetrievalPlanner

    mem = trajmem.TrajectoryMemory.from_keys(
        np.eye(4, dtype=np.float32), np.zeros((4, 8, 3), np.float32), fingerprint="sha256:x"
    )
    producer = trajmem.ConstantVelocityProducer(trajmem.encoders.CoordinateEncoder())
    with pytest.raises(ConfigError, match="fallback must be one of"):
        RetrievalPlanner(producer, mem, k=2, fallback="safest")
    assert RetrievalPlanner(producer, mem, k=2, fallback="least_risk").fallback == "least_risk"


def test_brake_along_keeps_the_path_and_slows_down_on_it():
    from trajmem_models.safety import brake_along

    arc = np.stack([10.0 * T, 0.02 * (10.0 * T) ** 2, np.arctan(0.04 * 10.0 * T)], -1)  # a curving path
    got = brake_along(arc, 10.0, 2.0)  # stops after 5 s, 25 m: the first 4 s cover 24 m
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(np.vstack([[0, 0], got[:, :2]]), axis=0).T))])
    np.testing.assert_allclose(s[1:], 10.0 * T - T**2, rtol=0, atol=0.05)  # v t - a t^2 / 2 along it
    np.testing.assert_allclose(got[:, 1], 0.02 * got[:, 0] ** 2, atol=0.15)  # on the path's chords
    hard = brake_along(arc, 10.0, 8.0)  # stops at 6.25 m, at 1.25 s, and stays
    np.testing.assert_allclose(hard[2:], np.repeat(hard[2:3], 6, axis=0))
    slow = brake_along(_straight(2.0 * T), 10.0, 1.0)  # never beyond the path's 8 m end
    assert slow[:, 0].max() == pytest.approx(8.0)
    standing = brake_along(np.zeros((8, 3)), 0.0, 1.0)
    assert np.isfinite(standing).all() and not standing.any()
    for bad in (dict(trajectory=np.zeros((7, 3))), dict(deceleration=0.0), dict(speed=float("nan"))):
        kw = {"trajectory": arc, "speed": 10.0, "deceleration": 2.0, **bad}
        with pytest.raises((ConfigError, trajmem.errors.ShapeError)):
            brake_along(**kw)


def test_where_every_candidate_collides_the_brake_fallback_stops_short_on_the_path():
    """Every candidate drives at 10 m/s into a car standing 32 m ahead: fallback='brake' keeps
    the least-risk candidate's path and brakes on it, the mildest deceleration that touches
    nothing (2 m/s², stopping at 25 m; 1 m/s² would not stop before it); the plan says it braked."""
    from types import SimpleNamespace

    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.safety import BRAKES, brake_along

    stopped = np.array([[32.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9]])
    cruise = _straight(10.0 * T)
    producer = trajmem.ConstantVelocityProducer(trajmem.encoders.CoordinateEncoder())
    mem = trajmem.TrajectoryMemory.build(
        np.stack([cruise] * 3).astype(np.float32), producer.encoder, progress=False
    )
    ctx = SimpleNamespace(safety=SafetyContext(speed=np.array([10.0]), agents=[stopped]))
    batch = SimpleNamespace(history=np.zeros((1, 4, 3), np.float32), speed=np.array([10.0], np.float32))
    gate = SafetyFilter()
    plan = RetrievalPlanner(producer, mem, k=3, gate=gate, exclude_column=None, fallback="brake").plan(
        batch, ctx
    )
    assert plan.fell_back.tolist() == [True] and plan.braked.tolist() == [True]
    mild = [
        a
        for a in BRAKES
        if np.isinf(first_contact(brake_along(cruise, 10.0, a)[None], stopped, speed=10.0))[0]
    ]
    np.testing.assert_allclose(plan.trajectory[0], brake_along(cruise, 10.0, mild[0]), atol=1e-5)
    assert mild[0] == 2.0 and not colliding(plan.trajectory, stopped, speed=10.0).any()
    paper = RetrievalPlanner(producer, mem, k=3, gate=gate, exclude_column=None).plan(batch, ctx)
    assert not paper.braked.any() and colliding(paper.trajectory, stopped, speed=10.0).all()
    free = SimpleNamespace(safety=SafetyContext(speed=np.array([10.0]), agents=[np.zeros((0, 7))]))
    kept = RetrievalPlanner(producer, mem, k=3, gate=gate, exclude_column=None, fallback="brake").plan(
        batch, free
    )
    assert not kept.braked.any() and np.allclose(kept.trajectory[0], cruise)  # nothing to avoid: not braked
    with pytest.raises(ConfigError, match="fallback='brake' needs a gate"):
        RetrievalPlanner(producer, mem, k=3, fallback="brake")
    with pytest.raises(ConfigError, match="index must be a scene"):
        gate.brake(cruise, ctx, 1)
