"""select(): masked argmax with fallback (property-based) and its bad inputs."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import trajmem
from trajmem.errors import ConfigError, NonFiniteError, ShapeError
from trajmem.gating import Gate, Reranker, select


def fake_result(b, k):
    ids = np.arange(b * k, dtype=np.int64).reshape(b, k)
    scores = np.sort(np.linspace(1, 0, b * k, dtype=np.float32).reshape(b, k), axis=1)[:, ::-1]
    traj = np.zeros((b, k, 8, 3), np.float32)
    traj[..., 0] = ids[..., None]
    return trajmem.SearchResult(
        ids=ids, scores=np.ascontiguousarray(scores), trajectories=traj, rows=ids, fingerprint="f"
    )


@st.composite
def case(draw):
    b, k = draw(st.integers(1, 5)), draw(st.integers(1, 12))
    s = draw(arrays(np.float64, (b, k), elements=st.sampled_from([0.0, 0.5, 1.0, 2.0, -1.0])))
    p = draw(arrays(np.float64, (b, k), elements=st.sampled_from([0.0, 0.1, 0.2, 0.21, 0.9, 1.0])))
    tau = draw(st.sampled_from([0.0, 0.2, 0.5, 1.0]))
    return fake_result(b, k), s, p, tau


@given(case())
def test_choice_passes_the_gate_whenever_any_candidate_does(c):
    res, s, p, tau = c
    sel = select(res, scores=s, failure_probability=p, tau=tau)
    for i in range(len(res)):
        ok = p[i] <= tau
        assert sel.fell_back[i] == (not ok.any())  # the flag is set exactly when all fail
        assert sel.kept[i] == ok.sum()
        if ok.any():
            assert p[i, sel.index[i]] <= tau
            assert s[i, sel.index[i]] == s[i][ok].max()
            assert sel.index[i] == np.flatnonzero(ok & (s[i] == s[i][ok].max()))[0]  # ties: best rank
        else:
            assert sel.index[i] == int(np.argmax(s[i]))  # the ungated ranking
        assert sel.ids[i] == res.ids[i, sel.index[i]]
        np.testing.assert_array_equal(sel.trajectories[i], res.trajectories[i, sel.index[i]])


@given(case())
def test_without_a_gate_it_is_the_argmax_of_the_scores(c):
    res, s, _, _ = c
    sel = select(res, scores=s)
    np.testing.assert_array_equal(sel.index, s.argmax(1))
    assert not sel.fell_back.any()
    plain = select(res)  # no scores: the retrieval ranking, i.e. the top-1
    np.testing.assert_array_equal(plain.index, 0)


def test_protocols_are_runtime_checkable():
    class R:
        def score(self, candidates, context):
            return -candidates.scores

    class G:
        def failure_probability(self, candidates, context):
            return np.zeros(candidates.ids.shape)

    assert isinstance(R(), Reranker) and isinstance(G(), Gate)
    res = fake_result(2, 4)
    sel = select(res, scores=R().score(res, None), failure_probability=G().failure_probability(res, None))
    np.testing.assert_array_equal(sel.index, 3)  # the reversed scores pick the last


def test_bad_inputs():
    res = fake_result(2, 3)
    with pytest.raises(ShapeError, match=r"\(2, 3\)"):
        select(res, scores=np.zeros((2, 4)))
    with pytest.raises(NonFiniteError):
        select(res, scores=np.full((2, 3), np.nan))
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        select(res, failure_probability=np.full((2, 3), 1.5))
    with pytest.raises(ConfigError, match="tau"):
        select(res, failure_probability=np.zeros((2, 3)), tau=2.0)
    with pytest.raises(ConfigError, match="SearchResult"):
        select(np.zeros((2, 3)))
