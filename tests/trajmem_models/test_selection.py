"""The scene scorer, the feasibility gate, their losses, and the retrieval planner."""

from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="trajmem_models needs torch")
pytest.importorskip("shapely")

import torch.nn.functional as F  # noqa: E402

import trajmem  # noqa: E402
from tests.conftest import DATA_DIR  # noqa: E402
from trajmem.errors import ConfigError, ShapeError  # noqa: E402
from trajmem_models.planner import RetrievalPlanner  # noqa: E402
from trajmem_models.scorer import (  # noqa: E402
    FeasibilityGate,
    SceneScorer,
    ScorerConfig,
    SelectionContext,
    SelectionData,
    SelectionTrainConfig,
    failures,
    gate_loss,
    kinematic_features,
    ranking_loss,
    scorer_loss,
    train_gate,
    train_scorer,
    two_phase,
)


def test_ranking_loss_on_known_inputs():
    pdms = torch.tensor([[1.0, 0.99, 0.5]])
    logits = torch.tensor([[2.0, 1.0, -1.0]])
    p = torch.sigmoid(logits) / 0.05
    logp = F.log_softmax(p, dim=1)
    expect = -(0.5 * logp[0, 0] + 0.5 * logp[0, 1])  # both within 0.02 of the best
    torch.testing.assert_close(ranking_loss(logits, pdms), expect)
    assert ranking_loss(torch.tensor([[-1.0, -1.0, 3.0]]), pdms) > ranking_loss(logits, pdms)


def test_gate_loss_on_known_inputs():
    fail = torch.tensor([[1.0, 0.0, 0.0]])
    separated = torch.tensor([[3.0, -1.0, -2.0]])  # failing candidate above both by > margin
    total, parts = gate_loss(separated, fail)
    assert parts["rank"] == 0.0
    bce = F.binary_cross_entropy_with_logits(separated, fail, pos_weight=torch.tensor(8.0))
    torch.testing.assert_close(total, bce)
    inverted = torch.tensor([[-1.0, 0.5, 0.0]])
    _, parts = gate_loss(inverted, fail)
    # hinge: max(0, 1 - (-1 - 0.5)) = 2.5 and max(0, 1 - (-1 - 0)) = 2.0
    assert parts["rank"] == pytest.approx(2.25)


def test_scorer_loss_weighs_comfort_failures_and_checks_shapes():
    logits = torch.zeros(1, 2, 6)
    labels = {h: torch.ones(1, 2) for h in ("nc", "dac", "ttc", "ep", "pdms")}
    labels["c"] = torch.tensor([[1.0, 0.0]])
    _, parts = scorer_loss(logits, labels)
    ln2 = float(np.log(2))
    # five unit-weight heads + the aggregate at log 2 each; C: (1·log2 + 5·log2) / 2
    assert parts["comp"] == pytest.approx(5 * ln2 + 3 * ln2, rel=1e-5)
    with pytest.raises(ShapeError):
        scorer_loss(torch.zeros(1, 2, 5), labels)


def test_the_imitation_term_is_the_cross_entropy_to_softmax_of_minus_l2_and_needs_distances():
    from trajmem_models.scorer import imitation_distances

    future = torch.zeros(1, 8, 3)
    future[0, :, 0] = torch.arange(1, 9, dtype=torch.float32)
    traj = future[:, None].repeat(1, 3, 1, 1)
    traj[0, 1, :, 1] += 1.0  # 1 m to the side everywhere
    traj[0, 2, :, 1] += 3.0
    l2 = imitation_distances(traj, future)
    torch.testing.assert_close(l2, torch.tensor([[0.0, 1.0, 3.0]]))
    labels = {h: torch.ones(1, 3) for h in ("nc", "dac", "ttc", "c", "ep", "pdms")}
    logits = torch.zeros(1, 3, 7)
    logits[0, :, 5] = torch.tensor([2.0, 0.0, -1.0])  # the imitation logit sits before the aggregate
    plain, _ = scorer_loss(logits[..., [0, 1, 2, 3, 4, 6]], labels)
    total, parts = scorer_loss(logits, {**labels, "l2": l2}, imitation_weight=2.0, imitation_sigma=0.5)
    target = torch.softmax(-l2 / 0.5, 1)
    expect = -(target * F.log_softmax(logits[..., 5], 1)).sum()
    assert parts["imitation"] == pytest.approx(float(expect), rel=1e-6)
    torch.testing.assert_close(total, plain + 2.0 * expect)
    with pytest.raises(ConfigError, match=r'labels\["l2"\]'):
        scorer_loss(logits, labels)
    with pytest.raises(ShapeError, match="futures"):
        imitation_distances(traj, future[:, :4])
    cfg = ScorerConfig(scene_dim=8, width=16, layout="single-head", imitation=True)
    assert cfg.outputs[-2:] == ("imitation", "pdms")
    torch.manual_seed(42)
    scorer = SceneScorer(cfg)
    ctx = SelectionContext(speed=torch.tensor([4.0]), command=torch.tensor([1]), scene=torch.randn(1, 3, 8))
    cands = _result(traj.numpy(), np.zeros((1, 3)))
    probs = scorer.metric_probabilities(cands, ctx)
    assert probs["imitation"].sum() == pytest.approx(1.0) and probs["pdms"].shape == (1, 3)
    np.testing.assert_allclose(probs["pdms"], scorer.score(cands, ctx))


def test_kinematic_features_and_schedule():
    traj = torch.zeros(1, 1, 8, 3)
    traj[0, 0, :, 0] = torch.arange(1, 9) * 5.0  # 10 m/s
    f = kinematic_features(traj, torch.tensor([8.0]))[0, 0] * 10
    torch.testing.assert_close(f, torch.tensor([8.0, 10.0, 10.0, 2.0, 2.0, 4.0, 0.0]))
    assert two_phase(0, 100, 5 / 8) == 0 and two_phase(61, 100, 5 / 8) == 0 and two_phase(62, 100, 5 / 8) == 1
    tc = SelectionTrainConfig()  # the paper's scorer recipe
    assert tc.epochs == (5, 3) and tc.batch_size == 32 and tc.weight_decay == 0.01
    assert tc.rates(0) == (1e-5, 1e-4) and tc.rates(1) == (2e-6, 2e-5)
    with pytest.raises(ConfigError, match="epochs must be"):
        SelectionTrainConfig(epochs=(0, 0))
    labels = {"nc": torch.tensor([[1.0, 0.0, 1.0]]), "dac": torch.tensor([[1.0, 1.0, 0.0]])}
    assert failures(labels).tolist() == [[0.0, 0.0, 1.0]]  # the paper's gate: DAC failures
    assert failures(labels, "nc+dac").tolist() == [[0.0, 1.0, 1.0]]
    with pytest.raises(ConfigError, match="gate target"):
        failures(labels, "ttc")


@pytest.fixture(scope="module")
def real_setup():
    scenes_dir = DATA_DIR / "scenes_nuscenes_mini"
    if not scenes_dir.exists():
        pytest.skip(f"nuScenes scenes not found at {scenes_dir}")
    from trajmem.producers import ConstantVelocityProducer
    from trajmem_models.labels import PDMEvaluator, load_scene
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    sc = load_scene(scenes_dir / "scene-0103.npz")
    enc = trajmem.encoders.FourierEncoder()
    vocab = np.load(DATA_DIR / "vocab_nuplan_8192.npy").astype(np.float32)
    mem = trajmem.TrajectoryMemory.build(vocab[:3000], enc, progress=False)
    times = sc.eligible_times()[::12]
    win = SceneWindows(sc, times)
    vec = VectorSceneEncoder(VectorSceneConfig(width=16, max_agents=8, max_lanes=8))
    with torch.no_grad():
        tok = vec.tokens(vec.featurize(sc, times))
    producer = ConstantVelocityProducer(enc)
    res = mem.search(producer.produce(win), 40)
    ev = PDMEvaluator([sc])
    labs = [ev.label_one(sc, int(t), res.trajectories[i]) for i, t in enumerate(times)]
    labels = {
        f: torch.as_tensor(np.stack([x[f] for x in labs]), dtype=torch.float32)
        for f in ("nc", "dac", "ttc", "c", "ep", "pdms")
    }
    data = SelectionData(
        traj=torch.as_tensor(res.trajectories),
        labels=labels,
        speed=torch.as_tensor(win.speed),
        command=torch.as_tensor(win.command),
        scene=tok,
    )
    return sc, mem, producer, win, tok, data


def test_planner_end_to_end_on_a_real_scene(real_setup):
    sc, mem, producer, win, tok, data = real_setup
    half = len(data) // 2
    tr = SelectionData(
        data.traj[:half],
        {k: v[:half] for k, v in data.labels.items()},
        data.speed[:half],
        data.command[:half],
        data.scene[:half],
    )
    va = SelectionData(
        data.traj[half:],
        {k: v[half:] for k, v in data.labels.items()},
        data.speed[half:],
        data.command[half:],
        data.scene[half:],
    )
    tc = SelectionTrainConfig(steps=6, batch_size=4, eval_every=3)
    scorer, info = train_scorer(
        tr, va, cfg=ScorerConfig(scene_dim=16, width=16, depth=1, heads=2), tc=tc, progress=False
    )
    assert info["val_selected_pdms"] >= info["initial"]
    gate, g_info = train_gate(scorer, tr, va, tc=tc, device="cpu", progress=False)
    assert g_info["target"] == "dac" and g_info["steps"] == 6 and info["device"] == "cpu"
    assert isinstance(scorer, trajmem.Reranker) and isinstance(gate, trajmem.Gate)
    ctx = SelectionContext(speed=win.speed, command=win.command, scene=tok)
    plan = RetrievalPlanner(producer, mem, k=40, scorer=scorer, gate=gate, tau=0.2).plan(win, ctx)
    b = len(win.speed)
    assert plan.trajectory.shape == (b, 8, 3) and plan.scores.shape == (b, 40)
    assert ((plan.failure_probabilities >= 0) & (plan.failure_probabilities <= 1)).all()
    np.testing.assert_array_equal(plan.trajectory, plan.candidates.trajectories[np.arange(b), plan.rank])
    strict = RetrievalPlanner(producer, mem, k=40, scorer=scorer, gate=gate, tau=0.0).plan(win, ctx)
    if (strict.failure_probabilities > 0).all():
        assert strict.fell_back.all()  # every candidate gated out: the ungated ranking decides
        np.testing.assert_array_equal(strict.rank, plan.scores.argmax(1))
    plain = RetrievalPlanner(producer, mem, k=5).plan(win)
    assert (plain.rank == 0).all()  # without a scorer the retrieval ranking decides


def test_planner_bad_inputs(real_setup):
    sc, mem, producer, win, tok, data = real_setup
    scorer = SceneScorer(ScorerConfig(scene_dim=16, width=16, depth=1, heads=2))
    with pytest.raises(ConfigError, match="k must be"):
        RetrievalPlanner(producer, mem, k=len(mem) + 1)
    with pytest.raises(ConfigError, match="tau"):
        RetrievalPlanner(producer, mem, tau=1.5)
    with pytest.raises(ConfigError, match="producer"):
        RetrievalPlanner(object(), mem)
    with pytest.raises(ConfigError, match="scorer"):
        RetrievalPlanner(producer, mem, scorer=object())
    with pytest.raises(ConfigError, match="context"):
        RetrievalPlanner(producer, mem, k=5, scorer=scorer).plan(win)
    with pytest.raises(ConfigError):
        FeasibilityGate(scorer).failure_probability(
            trajmem.SearchResult(
                ids=np.zeros((1, 2), np.int64),
                scores=np.zeros((1, 2), np.float32),
                trajectories=np.zeros((1, 2, 8, 3), np.float32),
                rows=np.zeros((1, 2), np.int64),
                fingerprint="x",
            ),
            SelectionContext(speed=np.zeros(1), command=np.array([7]), scene=np.zeros((1, 3, 16))),
        )


def test_train_selection_command_and_checkpoints(real_setup, tmp_path, capsys):
    import json

    from trajmem_models.cli import main
    from trajmem_models.labels import load_scenes
    from trajmem_models.labels.job import label_scenes
    from trajmem_models.scorer import load_gate, load_scorer

    scenes_dir = DATA_DIR / "scenes_nuscenes_mini"
    d = tmp_path / "scenes"
    d.mkdir()
    for name in ("scene-0103.npz", "scene-0553.npz"):
        (d / name).symlink_to(scenes_dir / name)
    sc, mem, producer, *_ = real_setup
    labels, _ = label_scenes(load_scenes(d), mem, producer, k=10, stride=40, progress=False)
    labels.save(tmp_path / "labels.h5")
    rc = main(
        [
            "train-selection",
            "--scenes",
            str(d),
            "--labels",
            str(tmp_path / "labels.h5"),
            "--steps",
            "3",
            "--width",
            "16",
            "--out",
            str(tmp_path / "sel"),
            "--quiet",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["out"] == str(tmp_path / "sel")
    assert (tmp_path / "sel" / "train-state" / "scorer" / "epoch-0000").is_dir()  # a state per epoch
    # --resume continues from the newest states: the same scorer again, and a table without --json
    args = ["train-selection", "--scenes", str(d), "--labels", str(tmp_path / "labels.h5"), "--steps", "3",
            "--width", "16", "--out", str(tmp_path / "sel"), "--quiet"]  # fmt: skip
    before = load_scorer(tmp_path / "sel" / "scorer").state_dict()
    assert main([*args, "--resume"]) == 0
    assert "scorer.val_selected_pdms" in capsys.readouterr().out
    for k, v in load_scorer(tmp_path / "sel" / "scorer").state_dict().items():
        assert torch.equal(v, before[k]), k
    scorer = load_scorer(tmp_path / "sel" / "scorer")
    gate = load_gate(tmp_path / "sel" / "gate", scorer)
    assert isinstance(gate, FeasibilityGate)
    meta = json.loads((tmp_path / "sel" / "scorer" / "config.json").read_text())
    assert meta["val_scene"] == "scene-0553" and meta["label_provenance"]["k"] == 10
    with pytest.raises(ConfigError, match="not a gate checkpoint"):
        load_gate(tmp_path / "nope", scorer)


def _side_task(n: int, seed: int):
    """Candidates that go left or right; the scene token says which side is drivable (PDMS 1)
    and which is not (0): a scorer must read the scene to rank them."""
    from trajmem_models.scorer import SelectionData

    g = torch.Generator().manual_seed(seed)
    k = 8
    side = torch.randint(0, 2, (n,), generator=g) * 2 - 1  # +1: the left is drivable
    y_end = (torch.rand(n, k, generator=g) * 2 - 1) * 6
    t = torch.arange(1, 9) / 8
    traj = torch.zeros(n, k, 8, 3)
    traj[..., 0] = 20 * t
    traj[..., 1] = y_end[..., None] * t**2
    good = ((y_end * side[:, None]) > 0).float()
    scene = torch.zeros(n, 3, 8)
    scene[:, 0, 0] = side.float()
    scene[:, 1:, 1:] = torch.randn(n, 2, 7, generator=g)
    labels = {f: good.clone() for f in ("nc", "dac", "ttc", "c", "ep", "pdms")}
    return SelectionData(traj, labels, torch.full((n,), 10.0), torch.ones(n, dtype=torch.long), scene)


def test_the_single_head_scorer_layout_learns_from_the_scene_and_scores_each_candidate_alone(tmp_path):
    from trajmem_models.scorer import load_scorer, save_module

    cfg = ScorerConfig(scene_dim=8, width=32, layout="single-head", dropout=0.0)
    tc = SelectionTrainConfig(steps=150, batch_size=16, lr=3e-3, ego_lr=3e-3, eval_every=50)
    scorer, info = train_scorer(_side_task(256, 1), _side_task(64, 2), cfg=cfg, tc=tc, progress=False)
    assert info["initial"] < 0.7 and info["val_selected_pdms"] > 0.9  # chance picks a good side ~half
    assert sum(isinstance(m, torch.nn.MultiheadAttention) and m.num_heads == 1 for m in scorer.modules()) == 1
    test = _side_task(4, 3)
    ctx = SelectionContext(speed=test.speed, command=test.command, scene=test.scene)
    scorer.eval()
    with torch.no_grad():
        full = scorer(test.traj, ctx)[0]
        other = test.traj.clone()
        other[:, 1:] = torch.flip(other[:, 1:], dims=[1]) * 0.3  # change every other candidate
        alone = scorer(other, ctx)[0]
    torch.testing.assert_close(full[:, 0], alone[:, 0])  # candidate 0's score ignores the rest
    back = load_scorer(save_module(scorer, tmp_path / "s", {"config": asdict(cfg)}))
    cands = trajmem.SearchResult(ids=np.zeros((4, 8), np.int64), scores=np.zeros((4, 8), np.float32),
                                 trajectories=test.traj.numpy(), rows=np.zeros((4, 8), np.int64),
                                 fingerprint="x")  # fmt: skip
    np.testing.assert_array_equal(back.score(cands, ctx), scorer.score(cands, ctx))
    assert back.cfg.layout == "single-head"
    with pytest.raises(ConfigError, match="scorer layout must be one of"):
        ScorerConfig(layout="multi")


def _result(traj, scores):
    b, k = traj.shape[:2]
    return trajmem.SearchResult(ids=np.zeros((b, k), np.int64), scores=np.asarray(scores, np.float32),
                                trajectories=np.asarray(traj), rows=np.zeros((b, k), np.int64),
                                fingerprint="x")  # fmt: skip


def test_per_candidate_scorer_and_gate_score_a_candidate_the_same_in_a_50_set_and_a_300_set(tmp_path):
    from trajmem_models.scorer import load_gate, save_module

    torch.manual_seed(42)
    scorer = SceneScorer(ScorerConfig(scene_dim=8, width=32, layout="single-head", prior=True))
    gate = FeasibilityGate(scorer, hidden=32, across_candidates=False)
    g = torch.Generator().manual_seed(42)
    traj = torch.randn(2, 300, 8, 3, generator=g) * 5
    cos = torch.rand(2, 300, generator=g)
    ctx = SelectionContext(speed=torch.tensor([5.0, 9.0]), command=torch.tensor([1, 2]),
                           scene=torch.randn(2, 3, 8, generator=g))  # fmt: skip
    big, small = _result(traj, cos), _result(traj[:, :50], cos[:, :50])
    np.testing.assert_allclose(scorer.score(big, ctx)[:, :50], scorer.score(small, ctx), rtol=1e-5, atol=1e-6)
    fp_big, fp_small = gate.failure_probability(big, ctx), gate.failure_probability(small, ctx)
    np.testing.assert_allclose(fp_big[:, :50], fp_small, rtol=1e-5, atol=1e-6)
    probs = scorer.metric_probabilities(small, ctx)
    assert set(probs) == {"nc", "dac", "ttc", "c", "ep", "pdms"} and probs["pdms"].shape == (2, 50)
    np.testing.assert_allclose(probs["pdms"], scorer.score(small, ctx))
    moved = _result(traj[:, :50], cos[:, :50] * 0.5)  # the prior is an input: other cosines, other scores
    assert not np.allclose(scorer.score(moved, ctx), scorer.score(small, ctx))
    attends = FeasibilityGate(scorer, hidden=32)  # the paper's gate attends across the set
    assert not np.allclose(
        attends.failure_probability(big, ctx)[:, :50], attends.failure_probability(small, ctx)
    )
    back = load_gate(save_module(gate, tmp_path / "g", {"hidden": 32, "across_candidates": False}), scorer)
    np.testing.assert_array_equal(back.failure_probability(small, ctx), gate.failure_probability(small, ctx))
    with pytest.raises(ShapeError, match="reads the retrieval prior"):
        scorer(traj, ctx)


def test_training_on_random_set_sizes_with_the_prior(tmp_path):
    data = _side_task(128, 1)
    data.prior = torch.rand(data.traj.shape[:2], generator=torch.Generator().manual_seed(1))
    val = _side_task(32, 2)
    val.prior = torch.rand(val.traj.shape[:2], generator=torch.Generator().manual_seed(2))
    cfg = ScorerConfig(scene_dim=8, width=32, dropout=0.0, prior=True)  # the decoder layout
    tc = SelectionTrainConfig(steps=60, batch_size=16, lr=3e-3, ego_lr=3e-3, eval_every=30, set_size=(2, 8))
    a, info = train_scorer(data, val, cfg=cfg, tc=tc, progress=False)
    b, _ = train_scorer(data, val, cfg=cfg, tc=tc, progress=False)
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb)  # the subsets are seeded
    assert info["set_size"] == (2, 8) and info["val_selected_pdms"] > info["initial"]
    gtc = SelectionTrainConfig(steps=20, batch_size=16, lr=1e-3, ego_lr=1e-3, set_size=(1, 8))
    gate, ginfo = train_gate(a, data, val, across_candidates=False, progress=False, tc=gtc)
    assert ginfo["across_candidates"] is False and not gate.across_candidates
    unbiased, uinfo = train_gate(
        a, data, val, across_candidates=False, pos_weight=1.0, select="log_loss", progress=False, tc=gtc
    )
    assert uinfo["select"] == "log_loss" and uinfo["pos_weight"] == 1.0 and uinfo["val_neg_log_loss"] < 0
    for kw, match in (({"select": "auc"}, "select must be one of"), ({"pos_weight": 0}, "pos_weight"),
                      ({"pos_weight": float("nan")}, "pos_weight"), ({"tau": 1.5}, "tau")):  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            train_gate(a, data, val, progress=False, tc=gtc, **kw)
    for bad in ((0, 4), (5, 2), (1.0, 3), 4):
        with pytest.raises(ConfigError, match="set_size"):
            SelectionTrainConfig(set_size=bad)
