"""The scorer's geometric inputs: contact with the agents' constant-velocity forecasts and steps
off the drivable area, computed once per candidate, and a scorer that reads them learns what
the scene tokens alone do not tell it."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("shapely", reason="the geometry needs the models extra (shapely)")
torch = pytest.importorskip("torch", reason="the scorer needs the torch extra")

import trajmem  # noqa: E402
from trajmem.errors import ConfigError, ShapeError  # noqa: E402
from trajmem_models.scene.scene import Scene  # noqa: E402
from trajmem_models.scene.vehicle import PACIFICA  # noqa: E402
from trajmem_models.scorer import (  # noqa: E402
    FeasibilityGate,
    SceneScorer,
    ScorerConfig,
    SelectionContext,
    SelectionData,
    SelectionTrainConfig,
    train_gate,
    train_scorer,
)
from trajmem_models.scorer.geometry import (  # noqa: E402
    GEOMETRY_FEATURES,
    GeometryContext,
    SceneGeometry,
    candidate_geometry,
)

T = 0.5 * np.arange(1, 9)
COLLIDES, URGENCY, CLEARANCE, OFF_SHARE, OFF_URGENCY = range(len(GEOMETRY_FEATURES))


def _road_scene(stopped_at: float | None = 32.0) -> Scene:
    """An ego at 10 m/s heading east at the origin on a 4 m wide straight road (y in [-2, 2]),
    and a car standing ``stopped_at`` m ahead of its rear axle."""
    n = 3
    ego = np.zeros((n, 7))
    ego[:, 0] = PACIFICA.rear_axle_to_center + 10.0 * 0.1 * np.arange(n)  # the centre, moving east
    ego[:, 3] = 10.0
    ego[:, 5:] = PACIFICA.length, PACIFICA.width
    agents = np.full((1, n, 7), np.nan)
    if stopped_at is not None:
        agents[0] = [stopped_at, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9]
    return Scene(
        name="road", ts=0.1 * np.arange(n), ego=ego, agents=agents, agent_type=np.array(["car"]),
        lanes=[np.array([[-50.0, 0.0], [200.0, 0.0]])],
        lane_polygons=[np.array([[-50.0, -2.0], [200.0, -2.0], [200.0, 2.0], [-50.0, 2.0]])], boundaries=[],
    )  # fmt: skip


def _straight(x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
    return np.stack([x, np.broadcast_to(y, x.shape), np.zeros(8)], -1)


def test_contact_and_leaving_the_road_are_read_from_the_scene():
    g = SceneGeometry.of(_road_scene(), 0)
    cruise = _straight(10.0 * T)  # into the standing car before 3 s
    brake = _straight(10.0 * T - 1.25 * T**2)  # stops about 6 m behind it
    swerve = _straight(10.0 * T, np.minimum(T, 2.0) * 3.0)  # 6 m to the left: off the 4 m road
    f = candidate_geometry(np.stack([cruise, brake, swerve]), g)
    assert f.shape == (3, len(GEOMETRY_FEATURES)) and f.dtype == np.float32
    assert f[:, COLLIDES].tolist() == [1.0, 0.0, 0.0]
    assert 0.0 < f[0, URGENCY] < 1.0 and f[1, URGENCY] == 0.0
    assert f[0, CLEARANCE] < 0.0 < f[1, CLEARANCE]  # overlapping circles against a gap
    assert f[0, OFF_SHARE] == 0.0 and f[1, OFF_SHARE] == 0.0
    assert 0.5 < f[2, OFF_SHARE] <= 1.0 and f[2, OFF_URGENCY] > 0.5  # off early and stays off
    assert np.isfinite(f).all() and f.min() >= -0.2 and f.max() <= 1.0
    empty = candidate_geometry(np.stack([cruise]), SceneGeometry.of(_road_scene(None), 0))
    assert empty[0, COLLIDES] == 0.0 and empty[0, CLEARANCE] == 1.0  # no agents: far from all
    for bad, err in ((np.zeros((2, 7, 3)), ShapeError), (np.full((1, 8, 3), np.nan), ConfigError)):
        with pytest.raises(err):
            candidate_geometry(bad, g)


def test_the_context_computes_each_candidate_once_and_keeps_the_batch_order():
    scene = _road_scene()
    ctx = GeometryContext.of(scene, [0, 1])
    rng = np.random.default_rng(42)
    traj = (_straight(10.0 * T)[None, None] + rng.normal(0, 1, (2, 30, 8, 3)) * [1, 1, 0.02]).astype(
        np.float32
    )
    full = ctx.features(traj)
    assert full.shape == (2, 30, len(GEOMETRY_FEATURES))
    np.testing.assert_array_equal(ctx.features(traj[:, :10]), full[:, :10])  # a prefix: remembered
    np.testing.assert_array_equal(ctx.features(traj[:, ::-1]), full[:, ::-1])
    for b, t in enumerate((0, 1)):
        np.testing.assert_array_equal(full[b], candidate_geometry(traj[b], SceneGeometry.of(scene, t)))
    with pytest.raises(ShapeError, match="B = 2 scenes"):
        ctx.features(traj[:1])


def _geometry_task(n: int, seed: int):
    """Sets of 8 straight candidates that differ only in where they stop: one that touches the
    standing car (whose distance is not in the scene tokens) scores 0, the others the further
    they get: the best stops just short of the car."""
    g = np.random.default_rng(seed)
    k = 8
    scenes, traj, good = [], np.zeros((n, k, 8, 3), np.float32), np.zeros((n, k), np.float32)
    progress = np.zeros((n, k), np.float32)
    for i in range(n):
        at = float(g.uniform(15.0, 40.0))
        sc = _road_scene(at)
        stop = np.sort(g.uniform(5.0, 45.0, k))  # where each candidate comes to rest
        stop[0] = 5.0  # one always stops short
        x = stop[:, None] * (1 - (1 - T / 4.0) ** 2)  # decelerating to a stop at 4 s
        traj[i, :, :, 0] = x
        geo = candidate_geometry(traj[i], SceneGeometry.of(sc, 0))
        good[i] = 1.0 - geo[:, COLLIDES]
        progress[i] = good[i] * stop / 45.0
        scenes.append(sc)
    labels = {f: torch.as_tensor(good) for f in ("nc", "dac", "ttc", "c")}
    labels["ep"] = labels["pdms"] = torch.as_tensor(progress)
    geo = torch.as_tensor(
        np.stack([GeometryContext.of(sc, [0]).features(t[None])[0] for sc, t in zip(scenes, traj)])
    )
    speed, command = torch.full((n,), 10.0), torch.ones(n, dtype=torch.long)
    data = SelectionData(torch.as_tensor(traj), labels, speed, command, torch.zeros(n, 2, 8), geometry=geo)
    return data, scenes


def test_a_scorer_with_the_geometry_learns_what_the_tokens_do_not_tell_and_reads_a_context():
    train, _ = _geometry_task(128, 1)
    val, _ = _geometry_task(48, 2)
    tc = SelectionTrainConfig(steps=120, batch_size=16, lr=3e-3, ego_lr=3e-3, eval_every=40, set_size=(2, 8))
    cfg = ScorerConfig(scene_dim=8, width=32, layout="single-head", dropout=0.0, geometry=True)
    with_geo, info = train_scorer(train, val, cfg=cfg, tc=tc, progress=False)
    plain = ScorerConfig(scene_dim=8, width=32, layout="single-head", dropout=0.0)
    _, info_plain = train_scorer(train, val, cfg=plain, tc=tc, progress=False)
    oracle = float(val.labels["pdms"].max(1).values.mean())
    assert info["val_selected_pdms"] >= 0.99 * oracle  # stops just short of the car
    assert info_plain["val_selected_pdms"] < 0.8 * oracle  # without the geometry: guesses
    # at inference the scorer computes the features from a GeometryContext: the same scores
    test, scenes = _geometry_task(3, 3)
    ctx_t = SelectionContext(speed=test.speed, command=test.command, scene=test.scene, geometry=test.geometry)
    geo_ctx = GeometryContext([SceneGeometry.of(sc, 0) for sc in scenes])
    ctx_g = SelectionContext(speed=test.speed, command=test.command, scene=test.scene, geometry=geo_ctx)
    cands = trajmem.SearchResult(ids=np.zeros((3, 8), np.int64), scores=np.zeros((3, 8), np.float32),
                                 trajectories=test.traj.numpy(), rows=np.zeros((3, 8), np.int64),
                                 fingerprint="x")  # fmt: skip
    np.testing.assert_allclose(with_geo.score(cands, ctx_g), with_geo.score(cands, ctx_t), rtol=1e-6)
    gtc = SelectionTrainConfig(steps=10, batch_size=16, lr=1e-3, ego_lr=1e-3)
    gate, _ = train_gate(with_geo, train, val, across_candidates=False, pos_weight=1.0, select="log_loss",
                         progress=False, tc=gtc)  # fmt: skip
    assert isinstance(gate, FeasibilityGate) and gate.failure_probability(cands, ctx_g).shape == (3, 8)
    no_geo = SelectionContext(speed=test.speed, command=test.command, scene=test.scene)
    with pytest.raises(ShapeError, match="reads the candidates' geometry"):
        with_geo.score(cands, no_geo)
    bad = SelectionContext(
        speed=test.speed, command=test.command, scene=test.scene, geometry=test.geometry[:, :4]
    )
    with pytest.raises(ShapeError, match="reads the candidates' geometry"):
        with_geo.score(cands, bad)
    assert SceneScorer(plain).score(cands, no_geo).shape == (3, 8)  # a scorer without it ignores it
