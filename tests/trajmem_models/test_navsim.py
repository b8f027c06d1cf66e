"""NAVSIM for real, against the vendored NAVSIM v2.2 and nuPlan-devkit (../shared/vendor): the
tracker and comfort ports equal NAVSIM's own; NAVSIM's scorer on real nuScenes scenes with known
answers, the built-in evaluator giving the same sub-scores; the agent's interface end to end
(real AgentInput / Scene objects from the nuScenes scenes and the KITTI frames, NAVSIM's
Trajectory, one training step, NAVSIM's scorer on its output); memories from NAVSIM scenes."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import DATA_DIR, VENDOR

if not (VENDOR / "navsim").is_dir() or not (VENDOR / "nuplan-devkit").is_dir():
    pytest.skip(
        f"NAVSIM / nuPlan-devkit sources not found in {VENDOR} (../shared/vendor)", allow_module_level=True
    )

torch = pytest.importorskip("torch")
try:
    import navsim.agents.abstract_agent  # noqa: F401
    import navsim.evaluate.pdm_score  # noqa: F401
except ImportError as exc:  # the sources are here, the packages their imports need are not
    pytest.skip(
        f"NAVSIM's imports need the navsim extra (pip install -e '.[navsim]' after torch): {exc}",
        allow_module_level=True,
    )

import trajmem  # noqa: E402
from trajmem.errors import ConfigError, FingerprintMismatchError  # noqa: E402
from trajmem_models.dynamics.tracker import initial_state, reference, simulate  # noqa: E402
from trajmem_models.labels import PDMEvaluator, load_scenes  # noqa: E402
from trajmem_models.labels.navsim_scorer import NavsimScorer  # noqa: E402

SCENES = DATA_DIR / "scenes_nuscenes_mini"
KITTI = DATA_DIR / "kitti_frames"
FIELDS = ("nc", "dac", "ddc", "tlc", "ttc", "lk", "c", "hc", "ep", "pdms", "epdms")


@pytest.fixture(scope="module")
def scenes():
    if not SCENES.exists():
        pytest.skip(f"nuScenes scenes not found at {SCENES}")
    return load_scenes(SCENES)


@pytest.fixture(scope="module")
def kitti():
    if not KITTI.exists():
        pytest.skip(f"KITTI frames not found at {KITTI}")
    from trajmem_models.kitti import load_kitti_frames

    return load_kitti_frames(KITTI)


def test_tracker_port_equals_navsims_pdm_simulator():
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    s = trajmem.synth.generate(64, seed=42)
    ref = reference(s.future)
    sim = PDMSimulator(TrajectorySampling(num_poses=40, interval_length=0.1))
    for speed, accel, yaw_rate in ((float(s.speed[0]), 0.4, 0.0), (0.1, -0.3, 0.05), (14.0, 0.0, -0.1)):
        ego = EgoState.build_from_rear_axle(
            StateSE2(0, 0, 0),
            StateVector2D(speed, 0),
            StateVector2D(accel, 0),
            0.0,
            TimePoint(0),
            get_pacifica_parameters(),
            angular_vel=yaw_rate,
        )
        states = np.zeros((len(ref), 41, 11))
        states[..., :3] = ref
        theirs = sim.simulate_proposals(states, ego)
        ours = simulate(ref, initial_state(speed, accel, yaw_rate))
        np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_comfort_port_equals_navsims():
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_comfort_metrics import ego_is_comfortable

    from trajmem_models.dynamics.comfort import comfort_terms

    s = trajmem.synth.generate(200, seed=42)
    fut = s.future.copy()
    fut[:50, :, 0] *= np.linspace(0.3, 1.7, 8)  # harsh speed changes: some fail
    states = simulate(reference(fut), initial_state(10.0, 0.5, 0.02))
    theirs = ego_is_comfortable(states, np.arange(41) * 0.1)
    ours = comfort_terms(states)
    np.testing.assert_array_equal(ours, theirs)
    assert 0 < ours.all(1).mean() < 1  # both outcomes are exercised


def _straight_and_swerve(scene, t):
    """Two candidates at the logged speed: straight on, and a 19 m swerve to the right."""
    speed = float(np.hypot(*scene.ego[t, 3:5]))
    x = speed * 0.5 * np.arange(1, 9)
    y = -np.array([0.5, 2, 4, 7, 10, 13, 16, 19], float)
    swerve = np.stack([x, y, np.arctan2(np.gradient(y), np.gradient(x))], 1)
    return np.stack([np.stack([x, np.zeros(8), np.zeros(8)], 1), swerve]).astype(np.float32)


def test_navsim_scorer_known_answers_and_the_builtin_agrees(scenes):
    """scene-0061: at t = 80 a stopped vehicle stands 18.5 m ahead (driving straight on hits it);
    at t = 100 the swerve to the right leaves the road. The logged human passes both."""
    sc = next(s for s in scenes if s.name == "scene-0061")
    vocab = np.load(DATA_DIR / "vocab_nuplan_8192.npy").astype(np.float32)
    rng = np.random.default_rng(42)
    ns, ev = NavsimScorer(scenes), PDMEvaluator(scenes)
    assert ns.version == "navsim-2.2-pdm"
    for t, check in ((80, lambda r: r["nc"][0] == 0.0), (100, lambda r: r["dac"][1] == 0.0 == r["pdms"][1])):
        cand = np.concatenate([_straight_and_swerve(sc, t), vocab[rng.choice(len(vocab), 30, replace=False)]])
        navsim, ours = ns.label_one(sc, t, cand), ev.label_one(sc, t, cand)
        for r in (navsim, ours):
            assert r["_human"]["nc"] == 1.0 and r["_human"]["dac"] == 1.0
            assert check(r)
        for f in FIELDS:
            np.testing.assert_allclose(ours[f], navsim[f], atol=1e-6, err_msg=f)
        assert np.isnan(navsim["ec"]).all()  # needs the previous frame's plan
    lab = ns.label([(sc.name, 100)], cand[None, :5])  # the batched LabelProvider call
    np.testing.assert_allclose(lab.pdms[0], navsim["pdms"][:5], atol=1e-6)


def _parts(tmp_path, vocab):
    from transformers import VJEPA2Config, VJEPA2Model

    from trajmem.encoders import TrajectoryEncoder
    from trajmem.encoders.transformer import TrajectoryEncoderConfig
    from trajmem_models.backbones import VJEPA2Backbone
    from trajmem_models.intent import IntentConfig, IntentPredictor
    from trajmem_models.scorer import FeasibilityGate, SceneScorer, ScorerConfig, save_module

    cfg = VJEPA2Config(
        hidden_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        crop_size=64,
        frames_per_clip=4,
        pred_hidden_size=32,
        pred_num_hidden_layers=1,
        pred_num_attention_heads=4,
    )
    torch.manual_seed(42)
    VJEPA2Model(cfg).save_pretrained(tmp_path / "backbone")  # a real checkpoint directory, built here
    backbone = VJEPA2Backbone.from_pretrained(str(tmp_path / "backbone"))
    enc = TrajectoryEncoder(TrajectoryEncoderConfig.small(), seed=42)
    enc.save(tmp_path / "encoder")
    pred = IntentPredictor.new(
        IntentConfig.small(scene_dim=backbone.token_dim, latent_dim=enc.latent_dim, depth=2),
        trajectory_fingerprint=enc.fingerprint,
        backbone=backbone.identity,
        backbone_fingerprint=backbone.fingerprint,
    )
    pred.save(tmp_path / "predictor")
    trajmem.TrajectoryMemory.build(vocab[:1500], enc, progress=False).save(tmp_path / "memory.h5")
    scorer = SceneScorer(ScorerConfig(scene_dim=backbone.token_dim, width=32, depth=1))
    save_module(scorer, tmp_path / "scorer", {"kind": "scorer", "config": scorer.cfg.__dict__})
    gate = FeasibilityGate(scorer, hidden=32)
    save_module(gate, tmp_path / "gate", {"kind": "gate", "hidden": 32})
    return {k: str(tmp_path / k) for k in ("backbone", "encoder", "predictor", "scorer", "gate")} | {
        "memory": str(tmp_path / "memory.h5")
    }


def test_agent_end_to_end(tmp_path, scenes, kitti):
    from hydra.utils import instantiate
    from navsim.common.dataclasses import Trajectory
    from omegaconf import OmegaConf

    from trajmem_models.navsim import AGENT_CONFIG, AutoJEPAAgent, navsim_scene, window_scene

    vocab = np.load(DATA_DIR / "vocab_nuplan_8192.npy").astype(np.float32)
    paths = _parts(tmp_path, vocab)
    cfg = OmegaConf.load(AGENT_CONFIG)
    cfg.checkpoints = paths
    cfg.k = 50
    agent = instantiate(cfg)  # the Hydra config as NAVSIM's scripts instantiate it
    assert isinstance(agent, AutoJEPAAgent) and agent.name() == "AutoJEPAAgent"
    sensors = agent.get_sensor_config()
    assert sensors.cam_f0 == [0, 1, 2, 3] and not sensors.lidar_pc and not sensors.cam_b0
    agent.initialize()

    i = 5
    scene = window_scene(
        kitti.history[i], kitti.future[i], kitti.speed[i], kitti.command[i],
        images=list(kitti.frames[i]), log_name="kitti-06", token="kitti_5",
    )  # fmt: skip
    traj = agent.compute_trajectory(scene.get_agent_input())
    assert isinstance(traj, Trajectory) and traj.poses.shape == (8, 3)
    assert traj.trajectory_sampling.interval_length == 0.5
    mem = agent.parts["memory"]
    assert (np.abs(mem.trajectories - traj.poses[None]).max(axis=(1, 2)) < 1e-6).any()  # a memory row

    # two training steps through NAVSIM's own Lightning module (compute_loss, get_optimizers)
    import pytorch_lightning as pl
    from navsim.planning.training.agent_lightning_module import AgentLightningModule

    samples = []
    for j in range(4):
        sj = window_scene(
            kitti.history[j], kitti.future[j], kitti.speed[j], kitti.command[j],
            images=list(kitti.frames[j]), log_name="kitti-06", token=f"kitti_{j}",
        )  # fmt: skip
        feats = agent.get_feature_builders()[0].compute_features(sj.get_agent_input())
        targets = agent.get_target_builders()[0].compute_targets(sj)
        np.testing.assert_allclose(targets["trajectory"].numpy(), kitti.future[j], atol=1e-4)
        samples.append((feats, targets))
    before = [p.detach().clone() for p in agent.parts["predictor"].model.parameters()]
    backbone_before = [p.detach().clone() for p in agent.parts["backbone"].model.parameters()]
    trainer = pl.Trainer(
        max_steps=2, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False,
    )  # fmt: skip
    trainer.fit(AgentLightningModule(agent), torch.utils.data.DataLoader(samples, batch_size=2))
    assert trainer.global_step == 2 and torch.isfinite(trainer.callback_metrics["train/loss_step"])
    after = list(agent.parts["predictor"].model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    backbone_after = list(agent.parts["backbone"].model.parameters())
    assert all(torch.equal(a, b) for a, b in zip(backbone_after, backbone_before))  # frozen
    assert not agent.parts["backbone"].model.training

    # the agent's plan on a nuScenes scene (KITTI frames as its camera), scored by NAVSIM's scorer
    agent.eval()
    sc = scenes[0]
    t = int(sc.eligible_times()[20])
    ns_scene = navsim_scene(sc, t, images=list(kitti.frames[i]))
    np.testing.assert_allclose(ns_scene.get_future_trajectory().poses, sc.window(t)[1], atol=1e-4)
    plan = agent.compute_trajectory(ns_scene.get_agent_input())
    lab = NavsimScorer([sc]).label([(sc.name, t)], plan.poses[None, None])
    assert lab.pdms.shape == (1, 1) and 0.0 <= lab.pdms[0, 0] <= 1.0


def test_agent_refuses_parts_that_do_not_belong_together(tmp_path):
    from trajmem.encoders import TrajectoryEncoder
    from trajmem.encoders.transformer import TrajectoryEncoderConfig
    from trajmem_models.backbones import VJEPA2Backbone
    from trajmem_models.intent import IntentConfig, IntentPredictor
    from trajmem_models.navsim import AutoJEPAAgent

    vocab = trajmem.synth.generate(400, seed=42).future
    enc = TrajectoryEncoder(TrajectoryEncoderConfig.small(), seed=42)
    other = TrajectoryEncoder(TrajectoryEncoderConfig.small(), seed=7)
    backbone = VJEPA2Backbone.small()
    pred = IntentPredictor.new(
        IntentConfig.small(scene_dim=backbone.token_dim, latent_dim=enc.latent_dim, depth=1),
        trajectory_fingerprint=enc.fingerprint,
    )
    stale = trajmem.TrajectoryMemory.build(vocab, other, progress=False)
    with pytest.raises(FingerprintMismatchError, match="rebuild the memory"):
        AutoJEPAAgent.from_parts(backbone=backbone, encoder=enc, predictor=pred, memory=stale)
    with pytest.raises(ConfigError, match="does not exist"):
        AutoJEPAAgent(
            {"backbone": "x", "encoder": str(tmp_path / "nope"), "predictor": "p", "memory": "m"}
        ).initialize()
    with pytest.raises(ConfigError, match="8 poses at 0.5 s"):
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

        AutoJEPAAgent(None, trajectory_sampling=TrajectorySampling(time_horizon=4, interval_length=0.1))


def test_memory_from_navsim_scenes(scenes, monkeypatch):
    from navsim.common.dataloader import SceneLoader

    from trajmem.data import from_navsim_scene_list, from_navsim_scenes
    from trajmem_models.navsim import navsim_scene

    built = {}
    for sc in scenes[:3]:
        for t in sc.eligible_times()[::30][:2]:
            s = navsim_scene(sc, int(t))
            built[s.scene_metadata.initial_token] = (s, sc.window(int(t))[1])
    w = from_navsim_scene_list([s for s, _ in built.values()], split="navtrain")
    np.testing.assert_allclose(w.future, np.stack([f for _, f in built.values()]), atol=1e-4)
    assert set(w.log) == {sc.name for sc in scenes[:3]} and (w.source == "navsim/navtrain").all()
    np.testing.assert_allclose(w.history[:, -1], 0.0, atol=1e-6)
    with pytest.raises(ConfigError, match="evaluation split"):
        from_navsim_scene_list([s for s, _ in built.values()], split="navtest")

    # NAVSIM's own SceneLoader; its disk read (OpenScene logs, absent here) replaced by the scenes
    loader = SceneLoader.__new__(SceneLoader)
    loader.scene_frames_dicts = dict.fromkeys(built)
    loader.synthetic_scenes = {}
    monkeypatch.setattr(loader, "get_scene_from_token", lambda tok: built[tok][0], raising=False)
    w2 = from_navsim_scenes(loader, split="navtrain", progress=False)
    np.testing.assert_array_equal(w2.future, w.future)
    mem = trajmem.TrajectoryMemory.build(w2.future, trajmem.encoders.FourierEncoder(), metadata=w2.metadata())
    res = mem.search(trajmem.Query(trajmem.encoders.FourierEncoder().encode(w2.future), mem.fingerprint), 1,
                     exclude={"log": w2.log})  # fmt: skip
    assert not (mem.metadata["log"][res.ids[:, 0]] == w2.log).any()


def test_label_command_with_navsims_scorer(tmp_path, capsys):
    import json

    from trajmem_models.cli import main
    from trajmem_models.labels.store import LabelSet

    if not SCENES.exists():
        pytest.skip(f"nuScenes scenes not found at {SCENES}")
    vocab = np.load(DATA_DIR / "vocab_nuplan_8192.npy")[:500].astype(np.float32)
    trajmem.TrajectoryMemory.build(vocab, trajmem.encoders.FourierEncoder(), progress=False).save(
        tmp_path / "m.h5"
    )
    d = tmp_path / "scenes"
    d.mkdir()
    (d / "scene-0553.npz").symlink_to(SCENES / "scene-0553.npz")
    args = ["label", "--scenes", str(d), "--memory", str(tmp_path / "m.h5"), "--k", "5", "--stride", "70"]
    assert main([*args, "--evaluator", "navsim", "--out", str(tmp_path / "n.h5"), "--quiet"]) == 0
    assert main([*args, "--out", str(tmp_path / "b.h5"), "--quiet"]) == 0
    capsys.readouterr()
    nav, ours = LabelSet.load(tmp_path / "n.h5"), LabelSet.load(tmp_path / "b.h5")
    assert nav.provenance["evaluator"] == "navsim-2.2-pdm" and ours.provenance["evaluator"] == "trajmem-pdm-3"
    np.testing.assert_allclose(nav.scores["pdms"], ours.scores["pdms"], atol=1e-6)
    assert json.dumps(nav.provenance)  # plain JSON, no pickle
