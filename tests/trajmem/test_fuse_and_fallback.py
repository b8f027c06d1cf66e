"""The fused score (GTRS's inference formula) and the least-risk fallback of select."""

from __future__ import annotations

import numpy as np
import pytest

import trajmem
from trajmem.errors import ConfigError
from trajmem.gating import fuse_scores


def _result(b: int = 6, k: int = 20) -> trajmem.SearchResult:
    rng = np.random.default_rng(42)
    scores = -np.sort(-rng.uniform(0.5, 1.0, (b, k)), axis=1).astype(np.float32)
    return trajmem.SearchResult(
        ids=np.tile(np.arange(k), (b, 1)),
        scores=scores,
        trajectories=np.zeros((b, k, 8, 3), np.float32),
        rows=np.tile(np.arange(k), (b, 1)),
        fingerprint="sha256:x",
    )


def test_fused_scores_are_the_scorer_at_lambda_0_and_the_retrieval_at_a_huge_lambda():
    res = _result()
    rng = np.random.default_rng(7)
    probs = {m: rng.uniform(0.05, 1.0, res.ids.shape) for m in ("nc", "dac", "ep")}
    w = {"nc": 1.0, "dac": 2.0, "ep": 0.5}
    scorer = sum(w[m] * np.log(probs[m]) for m in w)
    np.testing.assert_allclose(fuse_scores(probs, w, res.scores, prior_weight=0.0), scorer)
    huge = fuse_scores(probs, w, res.scores, prior_weight=1e6, temperature=0.01)
    np.testing.assert_array_equal(huge.argmax(1), np.zeros(len(res)))  # the top-1 retrieval
    sel = trajmem.select(res, scores=fuse_scores(probs, w, res.scores))
    np.testing.assert_array_equal(sel.index, scorer.argmax(1))
    with pytest.raises(ConfigError, match="have no probabilities"):
        fuse_scores(probs, {"ttc": 1.0}, res.scores)
    with pytest.raises(ConfigError, match="temperature > 0"):
        fuse_scores(probs, w, res.scores, temperature=0.0)


def test_least_risk_fallback_takes_the_lowest_failure_probability():
    res = _result(b=3, k=5)
    scores = np.tile(np.arange(5, 0, -1, dtype=np.float64), (3, 1))  # candidate 0 scores best
    fp = np.array([[0.9, 0.5, 0.3, 0.3, 0.8],  # every one rejected at tau 0.2
                   [0.1, 0.9, 0.9, 0.9, 0.9],  # candidate 0 kept
                   [0.7, 0.6, 0.9, 0.6, 0.95]])  # fmt: skip
    ungated = trajmem.select(res, scores=scores, failure_probability=fp, tau=0.2)
    least = trajmem.select(res, scores=scores, failure_probability=fp, tau=0.2, fallback="least_risk")
    assert ungated.index.tolist() == [0, 0, 0] and ungated.fell_back.tolist() == [True, False, True]
    assert least.index.tolist() == [2, 0, 1]  # lowest p; ties to the higher score
    assert least.fell_back.tolist() == [True, False, True]
    with pytest.raises(ConfigError, match="fallback must be one of"):
        trajmem.select(res, scores=scores, failure_probability=fp, fallback="other")
