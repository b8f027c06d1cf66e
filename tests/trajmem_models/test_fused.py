"""The cross-fit selection recipe as a planner's scorer and gate: the fused score, the
Platt-scaled gate, one directory that saves and loads them, and bad inputs refused."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="trajmem_models needs torch")
pytest.importorskip("shapely")

import trajmem  # noqa: E402
from trajmem.errors import ConfigError  # noqa: E402
from trajmem_models.calibration import PlattScaling  # noqa: E402
from trajmem_models.scorer import FeasibilityGate, SceneScorer, ScorerConfig, SelectionContext  # noqa: E402
from trajmem_models.scorer.fused import (  # noqa: E402
    DECISION,
    CalibratedGate,
    FusedScorer,
    load_selection,
    save_selection,
)


def _recipe():
    torch.manual_seed(42)
    cfg = ScorerConfig(scene_dim=8, width=16, layout="single-head", prior=True, imitation=True)
    scorer = SceneScorer(cfg)
    gate = FeasibilityGate(scorer, hidden=16, across_candidates=False)
    g = np.random.default_rng(42)
    traj = (g.normal(size=(2, 40, 8, 3)) * 4).astype(np.float32)
    cos = np.sort(g.uniform(0.5, 1.0, size=(2, 40)), axis=1)[:, ::-1].astype(np.float32)
    res = trajmem.SearchResult(ids=np.arange(80).reshape(2, 40), scores=cos, trajectories=traj,
                               rows=np.arange(80).reshape(2, 40), fingerprint="sha256:x")  # fmt: skip
    ctx = SelectionContext(
        speed=torch.tensor([4.0, 9.0]), command=torch.tensor([1, 0]), scene=torch.randn(2, 3, 8)
    )
    fused = FusedScorer(scorer, {"nc": 2.0, "dac": 2.0, "pdms": 1.0, "imitation": 0.3}, 0.1, 0.03)
    return fused, CalibratedGate(gate, PlattScaling(a=1.3, b=-0.4)), res, ctx


def test_the_fused_score_and_the_calibrated_gate_are_the_recipes_formulas():
    fused, cal, res, ctx = _recipe()
    probs = fused.scorer.metric_probabilities(res, ctx)
    want = trajmem.gating.fuse_scores(
        probs, dict(fused.weights), res.scores, prior_weight=0.1, temperature=0.03
    )
    np.testing.assert_allclose(fused.score(res, ctx), want)
    np.testing.assert_allclose(
        cal.failure_probability(res, ctx), cal.platt(cal.gate.failure_probability(res, ctx))
    )
    assert isinstance(fused, trajmem.Reranker) and isinstance(cal, trajmem.Gate)


def test_a_saved_selection_loads_back_and_chooses_the_same(tmp_path):
    fused, cal, res, ctx = _recipe()
    save_selection(tmp_path / "sel", fused, cal, 0.3, extra={"run": "test"})
    f2, c2, tau = load_selection(tmp_path / "sel")
    assert tau == 0.3 and dict(f2.weights) == dict(fused.weights) and c2.platt == cal.platt
    np.testing.assert_allclose(f2.score(res, ctx), fused.score(res, ctx), rtol=1e-6)
    np.testing.assert_allclose(c2.failure_probability(res, ctx), cal.failure_probability(res, ctx), rtol=1e-6)

    def pick(f, c, t):
        fp = c.failure_probability(res, ctx)
        return trajmem.select(
            res, scores=f.score(res, ctx), failure_probability=fp, tau=t, fallback="least_risk"
        ).index

    np.testing.assert_array_equal(pick(f2, c2, tau), pick(fused, cal, 0.3))


def test_bad_selections_are_refused(tmp_path):
    fused, cal, res, ctx = _recipe()
    with pytest.raises(ConfigError, match="weights must name some of the scorer's outputs"):
        FusedScorer(fused.scorer, {"speed": 1.0})
    with pytest.raises(ConfigError, match="tau must be a probability"):
        save_selection(tmp_path / "a", fused, cal, 1.5)
    other = CalibratedGate(FeasibilityGate(SceneScorer(fused.scorer.cfg), hidden=16), cal.platt)
    with pytest.raises(ConfigError, match="the fused scorer's own model"):
        save_selection(tmp_path / "a", fused, other, 0.2)
    with pytest.raises(ConfigError, match="holds no saved selection"):
        load_selection(tmp_path / "empty")
    save_selection(tmp_path / "b", fused, cal, 0.2)
    (tmp_path / "b" / DECISION).write_text(json.dumps({"weights": {"pdms": 1.0}}))
    with pytest.raises(ConfigError, match="is not a selection decision"):
        load_selection(tmp_path / "b")
