"""Candidate labels: the PDM-style evaluator on constructed scenes with known answers and on the
real nuScenes scenes, the tracker, the label store and command, the NAVSIM adapter's absence."""

import json
import sys

import numpy as np
import pytest

pytest.importorskip("shapely")
pytest.importorskip("scipy")

import trajmem  # noqa: E402
from tests.conftest import DATA_DIR  # noqa: E402
from trajmem.errors import ConfigError, ShapeError  # noqa: E402
from trajmem_models.dynamics.tracker import reference, track  # noqa: E402
from trajmem_models.labels import PDMEvaluator, Scene, load_scenes, pdm_score  # noqa: E402
from trajmem_models.labels.store import LabelSet  # noqa: E402

SCENES = DATA_DIR / "scenes_nuscenes_mini"
V = 10.0  # the ego's logged speed in the constructed scenes (m/s)


def straight_scene(agents=(), types=(), name="straight", road_half_width=3.5) -> Scene:
    """A straight road along +x (lane centre y = 0), the ego driving at 10 m/s, 10 Hz, 12 s."""
    t = np.arange(120) * 0.1
    ego = np.zeros((120, 7))
    ego[:, 0] = V * t
    ego[:, 3] = V
    ego[:, 5], ego[:, 6] = 4.08, 1.73
    ag = np.full((len(agents), 120, 7), np.nan)
    for i, (x, y, vx) in enumerate(agents):
        ag[i, :, 0] = x + vx * t
        ag[i, :, 1] = y
        ag[i, :, 2] = 0.0
        ag[i, :, 3] = vx
        ag[i, :, 4] = 0.0
        ag[i, :, 5], ag[i, :, 6] = 4.5, 1.9
    poly = np.array(
        [[-100, -road_half_width], [400, -road_half_width], [400, road_half_width], [-100, road_half_width]],
        float,
    )
    return Scene(
        name=name,
        ts=t,
        ego=ego,
        agents=ag,
        agent_type=np.array(types or ["VEHICLE"] * len(agents)),
        lanes=[np.column_stack([np.linspace(-100, 400, 200), np.zeros(200)])],
        lane_polygons=[poly],
        boundaries=[],
    )


def profile(speeds: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
    """An (8, 3) ego-frame trajectory with the given speed at each 0.5 s step (and lateral y)."""
    x = np.cumsum(np.asarray(speeds, float) * 0.5)
    yy = np.zeros(8) if y is None else np.asarray(y, float)
    head = np.arctan2(np.gradient(yy), np.gradient(x) + 1e-9)
    return np.stack([x, yy, head], axis=1).astype(np.float32)


CRUISE = profile(np.full(8, V))


def label(scene, cands, t=20):
    return PDMEvaluator([scene]).label([(scene.name, t)], np.asarray(cands)[None])


def ring_scene(radius=25.0, speed=12.0, half_width=2.0, n=120) -> Scene:
    """The ego circling at ``speed`` on a ring lane of ``radius`` (72 lane segments, each
    ``2 · half_width`` wide), 10 Hz."""
    t = np.arange(n) * 0.1
    a = speed / radius * t - np.pi / 2
    ego = np.zeros((n, 7))
    ego[:, 0], ego[:, 1], ego[:, 2] = radius * np.cos(a), radius * np.sin(a), a + np.pi / 2
    ego[:, 3], ego[:, 4] = -speed * np.sin(a), speed * np.cos(a)
    ego[:, 5], ego[:, 6] = 4.08, 1.73
    th = np.linspace(0, 2 * np.pi, 73)
    polys, lanes = [], []
    for t0, t1 in zip(th[:-1], th[1:] + 1e-3):
        ring = [(r, u) for r, u in ((radius - half_width, t0), (radius + half_width, t0),
                                    (radius + half_width, t1), (radius - half_width, t1))]  # fmt: skip
        polys.append(np.array([[r * np.cos(u), r * np.sin(u)] for r, u in ring]))
        lanes.append(radius * np.array([[np.cos(t0), np.sin(t0)], [np.cos(t1), np.sin(t1)]]))
    return Scene(name="ring", ts=t, ego=ego, agents=np.zeros((0, n, 7)), agent_type=np.array([], str),
                 lanes=lanes, lane_polygons=polys, boundaries=[])  # fmt: skip


def test_the_logged_driver_in_a_curve_starts_at_its_steering_angle_and_stays_on_the_road():
    """A tracker started from a steering angle of 0 (nuPlan's logged states) first drives
    straight and leaves a 4 m ring lane; started from the steering of the logged yaw rate,
    ``atan(wheelbase · ω / v)``, the logged driver stays in it (DAC = 1)."""
    from trajmem_models.dynamics.tracker import simulate
    from trajmem_models.labels.pdm import score_states

    scene, t = ring_scene(), 30
    assert scene.ego_states[t, 7] == pytest.approx(np.arctan(3.089 / 25.0), rel=1e-6)
    human = scene.window(t)[1][None].astype(np.float64)
    dac = {}
    for name, steer in (("logged yaw rate", None), ("zero", 0.0)):
        initial = scene.local_state(t)
        if steer is not None:
            initial[7] = steer
        states = simulate(reference(human), initial)
        states[..., :3] = scene.to_world(t, states[..., :3])
        dac[name] = float(score_states(scene, t, states)["dac"][0])
    assert dac == {"logged yaw rate": 1.0, "zero": 0.0}
    both = PDMEvaluator([scene]).label_one(scene, t, human.astype(np.float32))
    assert both["_human"]["dac"] == 1.0 and both["dac"].tolist() == [1.0]
    stopped = ring_scene()
    stopped.ego[:, 3:5] = 0.0  # logged speed 0 while the heading turns: no steering is inferred
    assert stopped.ego_states[:, 9].min() > 0.4 and not stopped.ego_states[:, 7].any()


def test_driving_into_a_stopped_car_is_an_at_fault_collision():
    scene = straight_scene(agents=[(20 + 30.0, 0.0, 0.0)])  # a stopped car 30 m ahead at t = 20
    brake = profile([9, 7, 5, 3, 1.5, 0.5, 0, 0])  # stops ~13 m ahead
    lab = label(scene, [CRUISE, brake])
    assert lab.nc[0, 0] == 0.0 and lab.pdms[0, 0] == 0.0
    assert lab.nc[0, 1] == 1.0 and lab.dac[0, 1] == 1.0
    cone = straight_scene(agents=[(50.0, 0.0, 0.0)], types=["TRAFFIC_CONE"])
    assert label(cone, [CRUISE]).nc[0, 0] == 0.5  # a static object
    rear = straight_scene(agents=[(20 - 8.0, 0.0, 14.0)])  # a faster car from behind
    assert label(rear, [brake]).nc[0, 0] == 1.0  # hit from behind: not the ego's fault


def test_time_to_collision_within_one_second():
    # NAVSIM's tracker brakes ahead of this reference and stops ~1 m short of the car; 0.9 s
    # ahead at its speed it reaches it
    scene = straight_scene(agents=[(20 + 37.0, 0.0, 0.0)])
    late = profile([10, 10, 10, 10, 10, 10, 3, 0])
    lab = label(scene, [late])
    assert lab.nc[0, 0] == 1.0 and lab.ttc[0, 0] == 0.0
    early = profile([8, 6, 4, 2, 0.5, 0, 0, 0])
    assert label(scene, [early]).ttc[0, 0] == 1.0


def test_leaving_the_road_fails_drivable_area():
    scene = straight_scene()
    y = np.array([0.2, 0.8, 1.8, 3.2, 5.0, 7.0, 9.0, 11.0])
    lab = label(scene, [CRUISE, profile(np.full(8, V), y)])
    assert lab.dac[0].tolist() == [1.0, 0.0]
    assert lab.pdms[0, 1] == 0.0


def test_braking_too_hard_is_uncomfortable():
    scene = straight_scene()
    hard = profile([5, 0, 0, 0, 0, 0, 0, 0])  # 10 m/s to 0 in about a second
    lab = label(scene, [CRUISE, hard])
    assert lab.c[0].tolist() == [1.0, 0.0]


def test_stopping_short_of_the_human_progress():
    scene = straight_scene()
    half = profile(np.full(8, V / 2))
    lab = label(scene, [CRUISE, half])
    assert lab.ep[0, 0] == pytest.approx(1.0, abs=0.02)
    # half the human's speed from the logged 10 m/s: the tracker needs ~2 s to slow down, so a
    # little more than half the progress
    assert 0.5 < lab.ep[0, 1] < 0.7
    stopped = straight_scene()
    stopped.ego[:, 0] = 200.0
    stopped.ego[:, 3] = 0.0
    short = label(stopped, [profile(np.full(8, 0.5))])  # < 5 m of progress for everyone: EP = 1
    assert short.ep[0, 0] == 1.0


def test_pdms_formula():
    assert pdm_score(1, 1, 1, 1, 1) == 1.0
    assert pdm_score(1, 1, 0.5, 1, 1) == pytest.approx((2.5 + 5 + 2) / 12)
    assert pdm_score(0.5, 1, 1, 0, 1) == pytest.approx(0.5 * 7 / 12)
    assert pdm_score(1, 0, 1, 1, 1) == 0.0


def test_tracker_follows_feasible_trajectories_and_not_infeasible_ones():
    s = trajmem.synth.generate(300, seed=42)
    tr, ref = track(s.future, s.speed), reference(s.future)
    err = np.hypot(tr.x - ref[..., 0], tr.y - ref[..., 1])
    assert np.median(err.max(1)) < 0.4 and err.mean() < 0.3  # NAVSIM's LQR lags by design
    jump = profile(np.full(8, V), [0, 0, 20, 20, 20, 20, 20, 20])[None]
    tj, rj = track(jump, V), reference(jump)
    assert np.hypot(tj.x - rj[..., 0], tj.y - rj[..., 1]).max() > 5.0


def test_bad_inputs_get_clear_errors():
    with pytest.raises(ConfigError, match="no road geometry"):
        Scene(
            name="bare",
            ts=np.arange(50) / 10,
            ego=np.zeros((50, 7)),
            agents=np.zeros((0, 50, 7)),
            agent_type=np.array([]),
            lanes=[],
            lane_polygons=[],
            boundaries=[],
        )
    good = straight_scene()
    with pytest.raises(ConfigError, match=r"ts must be seconds at 10 Hz.*100000"):  # microseconds
        fields = ("name", "ego", "agents", "agent_type", "lanes", "lane_polygons", "boundaries")
        Scene(**{k: getattr(good, k) for k in fields}, ts=good.ts * 1e6)
    ev = PDMEvaluator([good])
    with pytest.raises(ShapeError, match=r"\(B, K, 8, 3\)"):
        ev.label([("straight", 20)], np.zeros((1, 5, 8, 2)))
    with pytest.raises(ShapeError, match="scene times"):
        ev.label([("straight", 20), ("straight", 21)], np.zeros((1, 5, 8, 3)))
    with pytest.raises(ConfigError, match="unknown scene"):
        ev.label([("nope", 20)], np.zeros((1, 5, 8, 3)))
    with pytest.raises(ConfigError, match="4 s of logged future"):
        ev.label([("straight", 110)], np.zeros((1, 5, 8, 3)))
    bad = np.zeros((1, 2, 8, 3))
    bad[0, 0, 3, 0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        ev.label([("straight", 20)], bad)


@pytest.fixture(scope="module")
def real_scenes():
    if not SCENES.exists():
        pytest.skip(f"nuScenes scenes not found at {SCENES}")
    return load_scenes(SCENES)


def test_real_scenes_label_shapes_ranges_and_the_human(real_scenes):
    vocab = np.load(DATA_DIR / "vocab_nuplan_8192.npy").astype(np.float32)
    ev = PDMEvaluator(real_scenes)
    sc = real_scenes[0]
    times = sc.eligible_times()[::40][:3]
    lab = ev.label([(sc.name, t) for t in times], np.stack([vocab[:50]] * len(times)))
    for f, v in lab.as_dict().items():
        assert v.shape == (len(times), 50)
        if f == "ec":
            assert np.isnan(v).all()  # needs the previous frame's plan
        elif f != "progress":
            assert ((v >= 0) & (v <= 1)).all(), f
    r = ev.label_one(sc, int(times[0]), vocab[:5])
    assert r["_human"]["dac"] == 1.0 and r["_human"]["nc"] == 1.0


def test_label_job_store_and_provenance(real_scenes, tmp_path):
    from trajmem.producers import ConstantVelocityProducer
    from trajmem_models.labels.job import label_scenes

    enc = trajmem.encoders.FourierEncoder()
    vocab = np.load(DATA_DIR / "vocab_nuplan_8192.npy").astype(np.float32)
    mem = trajmem.TrajectoryMemory.build(vocab[:2000], enc, progress=False)
    labels, timing = label_scenes(
        real_scenes[:1],
        mem,
        ConstantVelocityProducer(enc),
        k=20,
        stride=50,
        progress=False,
        producer_name="cv",
    )
    assert labels.ids.shape == (len(labels.t), 20) and timing["candidates_per_s"] > 0
    path = labels.save(tmp_path / "labels.h5")
    back = LabelSet.load(path)
    np.testing.assert_array_equal(back.scores["pdms"], labels.scores["pdms"])
    assert back.provenance["memory_fingerprint"] == mem.fingerprint and back.provenance["k"] == 20
    assert back.provenance["evaluator"] == PDMEvaluator.version and "memory_keys_digest" in back.provenance


def test_label_command(real_scenes, tmp_path, capsys):
    from trajmem_models.cli import main

    mem = trajmem.TrajectoryMemory.build(
        np.load(DATA_DIR / "vocab_nuplan_8192.npy")[:1000].astype(np.float32),
        trajmem.encoders.FourierEncoder(),
        progress=False,
    )
    mem.save(tmp_path / "m.h5")
    d = tmp_path / "scenes"
    d.mkdir()
    (d / "scene-0061.npz").symlink_to(SCENES / "scene-0061.npz")
    rc = main(
        [
            "label",
            "--scenes",
            str(d),
            "--memory",
            str(tmp_path / "m.h5"),
            "--k",
            "10",
            "--stride",
            "60",
            "--out",
            str(tmp_path / "l.h5"),
            "--quiet",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["scene_times"] >= 2 and LabelSet.load(tmp_path / "l.h5").ids.shape[1] == 10


def test_navsim_scorer_without_navsim_is_a_clear_error(monkeypatch):
    import trajmem_models  # noqa: F401  (never an import error)
    from trajmem_models.labels.navsim_scorer import NavsimScorer

    for name in [m for m in sys.modules if m.split(".")[0] in ("navsim", "nuplan")] + ["navsim", "nuplan"]:
        monkeypatch.setitem(sys.modules, name, None)  # as if NAVSIM were not installed
    with pytest.raises(ConfigError, match="needs NAVSIM"):
        NavsimScorer([straight_scene()])


def test_vector_scene_encoder_is_a_scene_backbone(real_scenes):
    torch = pytest.importorskip("torch")
    from trajmem_models.backbones import SceneBackbone
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    enc = VectorSceneEncoder(VectorSceneConfig(width=32, max_agents=8, max_lanes=12))
    assert isinstance(enc, SceneBackbone)
    sc = real_scenes[0]
    feats = enc.featurize(sc, sc.eligible_times()[:3])
    tok = enc.tokens(feats)
    assert tok.shape == (3, 20, 32) and torch.isfinite(tok).all()
    assert feats[0][..., -1].sum() > 0 and feats[1][..., -1].sum() > 0  # real agents and lanes


def test_builtin_evaluator_imports_neither_navsim_nor_nuplan():
    """What users without NAVSIM run: labels with NAVSIM and nuPlan made unimportable."""
    import os
    import subprocess
    from pathlib import Path

    code = (
        "import sys\n"
        "sys.modules['navsim'] = None\n"
        "sys.modules['nuplan'] = None\n"
        "from tests.trajmem_models.test_labels import CRUISE, straight_scene, label\n"
        "lab = label(straight_scene(), [CRUISE])\n"
        "assert lab.pdms[0, 0] > 0.9, lab\n"
        "assert not any(m.startswith(('navsim', 'nuplan')) for m in sys.modules if sys.modules[m])\n"
    )
    root = Path(__file__).resolve().parents[2]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
