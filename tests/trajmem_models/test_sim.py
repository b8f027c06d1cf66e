"""Simulated scenes from highway-env: valid trajmem Scenes, deterministic for a seed, the logged
driver clean on the straight roads, and the command that writes them."""

import json

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="simulated scenes need the sim extra (highway-env)")
shapely = pytest.importorskip("shapely")

from trajmem_models.labels import PDMEvaluator, load_scene  # noqa: E402
from trajmem_models.sim import ENVS, config_for, generate_scenes, simulate_scene, split_of  # noqa: E402


@pytest.fixture(scope="module")
def scenes():
    return {env: simulate_scene(env, 3, duration_s=8.0) for env in ENVS}


def test_generated_scenes_are_valid_scenes(scenes):
    for env, sc in scenes.items():
        assert sc.ego.shape == (81, 7) and sc.agents.shape[1:] == (81, 7) and len(sc.agents) >= 3
        assert np.isfinite(sc.ego).all() and sc.meta["env"] == env and sc.meta["seed"] == 3
        speed = np.hypot(sc.ego[:, 3], sc.ego[:, 4])
        moving = speed > 1.0
        along = np.arctan2(sc.ego[moving, 4], sc.ego[moving, 3])  # heading = direction of motion
        assert np.abs(np.angle(np.exp(1j * (along - sc.ego[moving, 2])))).max() < 1e-6
        # lanes run in driving direction: the ego's heading agrees with its nearest lane's
        lane = sc.lanes[
            int(np.argmin([shapely.LineString(c).distance(shapely.Point(sc.ego[0, :2])) for c in sc.lanes]))
        ]
        i = int(np.argmin(np.linalg.norm(lane - sc.ego[0, :2], axis=1)))
        d = lane[min(i + 1, len(lane) - 1)] - lane[max(i - 1, 0)]
        assert abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - sc.ego[0, 2])))) < 0.3, env
        start = [a[0, :2] for a in sc.agents if np.isfinite(a[0, 0])] + [sc.ego[0, :2]]
        assert all(sc.drivable_area.contains(shapely.Point(p)) for p in start), env


def test_the_export_is_deterministic_for_a_seed_and_varies_across_seeds(tmp_path):
    a, b = simulate_scene("merge", 11, duration_s=6.0), simulate_scene("merge", 11, duration_s=6.0)
    np.testing.assert_array_equal(a.ego, b.ego)
    np.testing.assert_array_equal(a.agents, b.agents)
    assert not np.array_equal(a.ego, simulate_scene("merge", 12, duration_s=6.0).ego)
    assert config_for("highway", 5) == config_for("highway", 5)
    assert {split_of(s) for s in range(16)} == {"train", "test"} and split_of(8) == "test"
    path = generate_scenes("merge", 2, seed=11, out=tmp_path, duration_s=6.0, progress=False)[0]
    back = load_scene(path)  # the written scene reads back as it was made (no pickle)
    np.testing.assert_array_equal(back.ego, a.ego)
    assert back.meta == json.loads(json.dumps(a.meta)) and back.name == "merge-000011"


def test_a_scene_is_the_same_whatever_the_process_made_before_it():
    """highway-env's IntersectionEnv writes its driver parameters onto the IDMVehicle class (for
    an intersection seed whose drivers are IDM) for the rest of the process: a highway scene
    made after one must still be what its seed gives in a fresh process."""
    from highway_env.vehicle.behavior import IDMVehicle

    assert config_for("intersection", 3).driver == "idm"
    wanted = IDMVehicle.DISTANCE_WANTED
    before = simulate_scene("highway", 2, duration_s=3.0)
    simulate_scene("intersection", 3, duration_s=1.0)
    assert IDMVehicle.DISTANCE_WANTED != wanted  # what highway-env did: the class is changed
    after = simulate_scene("highway", 2, duration_s=3.0)
    assert IDMVehicle.DISTANCE_WANTED == wanted
    np.testing.assert_array_equal(before.ego, after.ego)
    np.testing.assert_array_equal(before.agents, after.agents)


def test_roundabout_drivers_keep_to_the_rings_curve_speed(scenes):
    """highway-env's drivers took its 20 m ring at 15–17 m/s (10–15 m/s² sideways): capped at
    √(4 m/s² · 20 m) on every lane of the roundabout, approaches included; a road without
    curves keeps its limits."""
    from trajmem_models.sim.highway import ROUNDABOUT_LAT_ACC, keep_to_curve_speed, make_environment

    cap = np.sqrt(ROUNDABOUT_LAT_ACC * 20.0)
    tracks = np.concatenate([scenes["roundabout"].ego[None], scenes["roundabout"].agents])
    speed = np.hypot(tracks[..., 3], tracks[..., 4])
    assert np.nanmax(speed) <= cap + 1e-6 and np.nanmax(speed) > 0.8 * cap
    assert np.nanmax(np.hypot(scenes["highway"].ego[:, 3], scenes["highway"].ego[:, 4])) > 20  # untouched
    genv, _ = make_environment(config_for("highway", 3))
    road = genv.unwrapped.road
    limits = [lane.speed_limit for ends in road.network.graph.values() for g in ends.values() for lane in g]
    assert keep_to_curve_speed(road) == float("inf")
    assert limits == [
        lane.speed_limit for ends in road.network.graph.values() for g in ends.values() for lane in g
    ]


@pytest.mark.parametrize("env", ["highway", "merge", "roundabout"])
def test_the_logged_driver_scores_nc_and_dac_1_on_highway_merge_and_roundabout(env, scenes):
    sc = scenes[env]
    ev = PDMEvaluator([sc])
    for t in sc.eligible_times()[::10]:
        lab = ev.label_one(sc, int(t), sc.window(int(t))[1][None])
        assert lab["nc"][0] == 1 and lab["dac"][0] == 1, (env, int(t), lab)


def test_the_sim_command_writes_scenes(tmp_path, capsys):
    from trajmem_models.cli import main

    args = ["sim", "--env", "merge", "--env", "roundabout", "--scenes", "2", "--seed", "4", "--duration", "5"]
    rc = main([*args, "--out", str(tmp_path), "--quiet", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["scenes"] == 4 and len(list(tmp_path.rglob("scene-*.npz"))) == 4


def test_one_closed_loop_episode_runs_end_to_end_with_a_retrieval_planner():
    """The retrieval planner drives the ego in highway-env (replanning every 0.5 s, tracked by
    NAVSIM's tracker, the others reacting); highway-env's IDM driver is the reference."""
    import trajmem
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.sim.closed_loop import RetrievalDriver, drive

    train = [simulate_scene("highway", s, duration_s=10.0) for s in (1, 2)]
    fut = np.concatenate([np.stack([sc.window(int(t))[1] for t in sc.eligible_times()]) for sc in train])
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(fut, enc, progress=False)
    planner = RetrievalPlanner(trajmem.ConstantVelocityProducer(enc), mem, k=5)
    ep = drive("highway", 8, RetrievalDriver(planner), duration_s=4.0, render=True, name="cv-retrieval")
    ref = drive("highway", 8, "idm", duration_s=4.0)
    for e in (ep, ref):
        assert 0 < e.seconds <= 4.0 and e.distance_m > 10 and 0 <= e.completed <= 1
        assert e.collisions in (0, 1) and e.offroad_s >= 0 and 0 <= e.uncomfortable_plans <= 1
    assert ep.driver == "cv-retrieval" and len(ep.frames) == 8 and ep.frames[0].ndim == 3
    with pytest.raises(trajmem.errors.ConfigError, match="finite"):
        drive("merge", 1, lambda h, v: np.zeros((7, 3)), duration_s=1.0)


def test_a_tiny_training_run_on_generated_scenes_lowers_its_validation_loss():
    pytest.importorskip("torch", reason="training needs the torch extra (pip install 'trajmem[models]')")
    import trajmem
    from trajmem_models.intent import IntentConfig
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent

    made = [simulate_scene("highway", s, duration_s=10.0) for s in range(1, 7)]
    windows = [SceneWindows(sc, sc.eligible_times()[::4]) for sc in made]
    hist = np.concatenate([w.history for w in windows])
    command = np.concatenate([w.command for w in windows])
    future = np.concatenate([w.future for w in windows])
    samples = IntentSamples(
        ids=[str(i) for i in range(len(hist))], history=hist, command=command, future=future
    )
    n = len(hist)
    enc = trajmem.encoders.FourierEncoder()
    cfg = IntentConfig.small(
        width=32, depth=1, heads=2, latent_dim=enc.latent_dim, use_images=False, dropout=0.0
    )
    tc = IntentTrainConfig(lr=2e-3, epochs=6, batch_size=8, keep="best", amp="off")
    tr, va = np.arange(n * 3 // 4), np.arange(n * 3 // 4, n)
    r = train_intent(samples, tr, va, trajectory_encoder=enc, config=cfg, train_config=tc, progress=False)
    assert r.best_val_cos > r.initial_val_cos + 0.05, (r.initial_val_cos, r.best_val_cos)


def test_a_cached_scene_of_another_duration_is_made_again(tmp_path):
    short = load_scene(generate_scenes("merge", 1, seed=21, out=tmp_path, duration_s=4.0, progress=False)[0])
    longer = load_scene(generate_scenes("merge", 1, seed=21, out=tmp_path, duration_s=6.0, progress=False)[0])
    assert short.n_steps == 41 and longer.n_steps == 61 and longer.meta["duration_s"] == 6.0


def test_the_vector_scene_encoder_trains_end_to_end_with_the_intent_predictor():
    pytest.importorskip("torch", reason="training needs the torch extra (pip install 'trajmem[models]')")
    """Scene tokens from the vector encoder, trained jointly: its weights move, the validation
    cosine rises, and the predictor records which encoder it was trained with."""
    import torch

    import trajmem
    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.training import IntentSamples, IntentTrainConfig, VectorScenes, train_intent
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    made = [simulate_scene("merge", s, duration_s=10.0) for s in range(1, 6)]
    vec = VectorSceneEncoder(VectorSceneConfig(width=16, max_agents=6, max_lanes=6))
    wins, ag, ln = [], [], []
    for sc in made:
        times = sc.eligible_times()[::4]
        wins.append(SceneWindows(sc, times))
        a, m = vec.featurize(sc, times)
        ag.append(a.numpy())
        ln.append(m.numpy())
    hist, cmd, fut = (np.concatenate([getattr(w, k) for w in wins]) for k in ("history", "command", "future"))
    samples = IntentSamples(ids=[str(i) for i in range(len(hist))], history=hist, command=cmd, future=fut)
    enc = trajmem.encoders.FourierEncoder()
    cfg = IntentConfig.small(width=32, depth=1, heads=2, latent_dim=enc.latent_dim, scene_dim=16, dropout=0.0)
    before = {k: v.clone() for k, v in vec.state_dict().items()}
    n = len(hist)
    tr, va = np.arange(n * 3 // 4), np.arange(n * 3 // 4, n)
    scenes = VectorScenes(vec, np.concatenate(ag), np.concatenate(ln))
    tc = IntentTrainConfig(lr=2e-3, epochs=5, batch_size=8, keep="best", amp="off")
    kw = dict(trajectory_encoder=enc, vector_scenes=scenes, train_config=tc, progress=False)
    r = train_intent(samples, tr, va, config=cfg, **kw)
    assert r.best_val_cos > r.initial_val_cos + 0.05, (r.initial_val_cos, r.best_val_cos)
    assert any(not torch.equal(before[k], v) for k, v in vec.state_dict().items())  # trained, not frozen
    assert r.predictor.extra["training"]["scene_encoder"]["fingerprint"] == vec.fingerprint
    with torch.no_grad():
        tok = scenes.tokens(va[:3], "cpu").numpy()
    q = r.predictor.produce(IntentBatch(history=hist[va[:3]], command=cmd[va[:3]], scene=tok))
    assert q.latents.shape[0] == 3
    with pytest.raises(trajmem.errors.ConfigError, match="scene_dim"):
        small = IntentConfig.small(width=32, depth=1, heads=2, latent_dim=enc.latent_dim, scene_dim=8)
        train_intent(samples, tr, va, config=small, **kw)


def test_the_full_planner_drives_closed_loop_on_the_live_scene():
    pytest.importorskip("torch", reason="training needs the torch extra (pip install 'trajmem[models]')")
    """Scorer, gate and a scene-token intent predictor see the scene as it is so far (every
    vehicle up to now, the road's lanes) at every replan."""
    import torch

    import trajmem
    from trajmem_models.intent import IntentConfig, IntentPredictor
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.scorer import FeasibilityGate, SceneScorer, ScorerConfig
    from trajmem_models.sim.closed_loop import SceneRetrievalDriver, _LiveScene, drive
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder, featurize

    sc = simulate_scene("highway", 2, duration_s=10.0)
    fut = np.stack([sc.window(int(t))[1] for t in sc.eligible_times()])
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(fut, enc, progress=False)
    vec = VectorSceneEncoder(VectorSceneConfig(width=16, max_agents=6, max_lanes=6))
    cfg = IntentConfig.small(width=32, depth=1, heads=2, latent_dim=enc.latent_dim, scene_dim=16)
    pred = IntentPredictor.new(cfg, trajectory_fingerprint=enc.fingerprint, seed=42)
    torch.manual_seed(42)
    scorer = SceneScorer(ScorerConfig(scene_dim=16, width=16, depth=1, heads=2))
    planner = RetrievalPlanner(pred, mem, k=6, scorer=scorer, gate=FeasibilityGate(scorer), tau=0.2,
                               exclude_column=None)  # fmt: skip
    seen = []

    class Recording(SceneRetrievalDriver):
        def plan(self, history, speed, scene, t, command=1):
            seen.append((scene.n_steps, t, featurize(scene, t, vec.cfg)[1][:, -1].sum()))
            return super().plan(history, speed, scene, t, command=command)

    ep = drive("highway", 8, Recording(planner, vec), duration_s=3.0, name="full planner")
    assert 0 < ep.seconds <= 3.0 and ep.distance_m > 5 and ep.driver == "full planner"
    assert [t for _, t, _ in seen] == [15 + 5 * i for i in range(len(seen))]  # 1.5 s history, then 0.5 s
    assert all(n == t + 1 for n, t, _ in seen) and all(lanes > 0 for *_, lanes in seen)
    assert isinstance(_LiveScene, type)


def test_closed_loop_commands_come_from_the_route():
    """Where highway-env plans a route (intersection), the driver is told to turn before the
    turn; on a highway (no route) it is always told "straight"; a fixed command is checked."""
    import pytest

    from trajmem.errors import ConfigError
    from trajmem_models.sim.closed_loop import RetrievalDriver, drive

    class Told:
        uses_command = True

        def __init__(self):
            self.commands = []

        def plan(self, history, speed, command=1):
            self.commands.append(command)
            t = np.arange(1, 9) * 0.5
            return np.stack([max(speed, 3.0) * t, 0 * t, 0 * t], 1)

    turning, straight = Told(), Told()
    ep = drive("intersection", 8, turning, duration_s=6.0)
    assert set(turning.commands) - {1} and ep.commands == [turning.commands.count(c) for c in range(3)]
    hw = drive("highway", 8, straight, duration_s=2.0)
    assert set(straight.commands) == {1}
    # route completion: only where there is a route; the straight-driving planner leaves the
    # left-turning route, highway-env's own driver follows it further
    idm = drive("intersection", 16, "idm", duration_s=12.0)
    cv = drive("intersection", 16, Told(), duration_s=12.0)
    assert hw.route_completion is None and 0.0 < cv.route_completion < idm.route_completion <= 1.0
    with pytest.raises(ConfigError, match="command must be 0"):
        RetrievalDriver(None, command=5)


def test_a_vector_scene_encoder_checkpoint_round_trips_and_refuses_others(tmp_path):
    pytest.importorskip("torch", reason="training needs the torch extra (pip install 'trajmem[models]')")
    import torch

    from trajmem.errors import ConfigError
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    sc = simulate_scene("merge", 3, duration_s=4.0)
    vec = VectorSceneEncoder(VectorSceneConfig(width=16, max_agents=4, max_lanes=4), seed=7)
    back = VectorSceneEncoder.load(vec.save(tmp_path / "vec"))
    inputs = vec.featurize(sc, [20, 30])
    assert back.fingerprint == vec.fingerprint
    assert torch.equal(back.tokens(inputs), vec.tokens(inputs))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text('{"format": "trajmem-intent-predictor"}')
    (tmp_path / "other" / "model.safetensors").write_bytes(b"")
    with pytest.raises(ConfigError, match="not a vector scene encoder"):
        VectorSceneEncoder.load(tmp_path / "other")
    with pytest.raises(ConfigError, match="config.json"):
        VectorSceneEncoder.load(tmp_path / "missing")


def test_split_seeds_are_the_first_seeds_of_each_split_and_never_shared():
    import pytest

    from trajmem.errors import ConfigError
    from trajmem_models.sim import split_seeds

    seeds = split_seeds(10, 3, ["merge", "highway"])
    assert set(seeds) == {(e, w) for e in ("merge", "highway") for w in ("train", "test")}
    for env in ("merge", "highway"):
        tr, te = seeds[(env, "train")], seeds[(env, "test")]
        assert len(tr) == 5 and len(te) == 2 and not set(tr) & set(te)
        assert all(split_of(s) == "train" for s in tr) and all(split_of(s) == "test" for s in te)
        assert tr == [s for s in range(1, max(tr) + 1) if split_of(s) == "train"]  # the first ones
    with pytest.raises(ConfigError, match="unknown environments"):
        split_seeds(1, 1, ["parking"])
    with pytest.raises(ConfigError, match="n_train"):
        split_seeds(-1, 1)


def test_the_route_command_on_the_inner_ring_of_a_roundabout_before_a_one_lane_exit():
    """highway-env's own walk along a route keeps the current lane number, which a one-lane exit
    lacks (IndexError); the command walks the route's lanes itself."""
    import warnings
    from types import SimpleNamespace

    from trajmem_models.sim.closed_loop import route_command
    from trajmem_models.sim.highway import _gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        genv = _gym().make(ENVS["roundabout"], config=config_for("roundabout", 1).highway_env_config())
        genv.reset(seed=1)
    road = genv.unwrapped.road
    inner = road.network.graph["ee"]["nx"][1]
    assert len(road.network.graph["nx"]["nxs"]) == 1  # the exit has one lane
    ego = SimpleNamespace(lane_index=("ee", "nx", 1), position=inner.position(inner.length - 3, 0.0),
                          speed=10.0, heading=inner.heading_at(inner.length - 3))  # fmt: skip
    route = [("ee", "nx", None), ("nx", "nxs", None)]
    assert route_command(road, ego, route) == 2  # leaving the ring: to the right
    assert route_command(road, ego, [("a", "b", 0)]) == 1  # not on the route: straight
    genv.close()
