"""The canonical re-score on its own: any shortlist holding the exact top-K, any hint, the
shared prefilter of long overlapping shortlists — always the exact result."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trajmem.index import canonical_topk
from trajmem.index.canonical import SHARED_MIN_ROWS

pytestmark = pytest.mark.usefixtures("kernel_mode")  # each test with the kernel and without


def _exact(keys, q64, ids, k):
    s = (keys.astype(np.float64) @ q64.T).astype(np.float32).T  # (B, N)
    rows = np.stack([np.lexsort((ids, -r))[:k] for r in s])
    return rows, np.take_along_axis(s, rows, 1)


def _unit(rng, n, d):
    x = rng.standard_normal((n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 40),
    extra=st.integers(0, 300),
    p_hint=st.floats(0.0, 1.0),
    dup=st.sampled_from(["none", "exact", "near"]),
)
def test_hints_never_change_the_result(seed, k, extra, p_hint, dup):
    rng = np.random.default_rng(seed)
    n, d, b = 600, 24, 9  # nine queries: the grouped pass of a batch
    keys = _unit(rng, n, d)
    q = _unit(rng, b, d)
    if dup == "exact":  # tied scores: exact copies of a few rows, broken by id
        keys[rng.integers(0, n, 50)] = keys[0]
    elif dup == "near":  # near-ties finer than float32 resolves, right at the K-th score
        near = q[0] + 1e-6 * rng.standard_normal((200, d))
        keys[:200] = near / np.linalg.norm(near, axis=1, keepdims=True)
    q64 = q.astype(np.float64)
    ids = rng.permutation(n).astype(np.int64) * 3
    rows, scores = _exact(keys, q64, ids, k)
    # every row tying with the K-th joins, then random others (some listed twice)
    short = []
    for i in range(b):
        s = (keys.astype(np.float64) @ q64[i]).astype(np.float32)
        tie = np.flatnonzero(s >= scores[i, -1])
        short.append(rng.permutation(np.r_[tie, rng.integers(0, n, extra)]))
    hints = [rng.random(len(r)) < p_hint for r in short]
    a = canonical_topk(keys, short, q64, ids, k)
    h = canonical_topk(keys, short, q64, ids, k, likely=hints)
    np.testing.assert_array_equal(a[0], rows)
    np.testing.assert_array_equal(a[1], scores)
    np.testing.assert_array_equal(h[0], rows)
    np.testing.assert_array_equal(h[1], scores)


def test_long_overlapping_shortlists_share_one_prefilter_and_stay_exact():
    """Five queries shortlisting the same thousands of rows, as standstill queries do (the
    shared float32 pass reads each row once for all five), next to three ordinary ones."""
    rng = np.random.default_rng(42)
    n, d, k = 8000, 32, 50
    keys = _unit(rng, n, d)
    q = _unit(rng, 8, d)
    # 100 near-copies of each of the five: their top-K ties finer than float32 resolves
    near = np.repeat(q[:5], 100, axis=0) + 1e-6 * rng.standard_normal((500, d))
    keys[:500] = near / np.linalg.norm(near, axis=1, keepdims=True)
    q64 = q.astype(np.float64)
    ids = np.arange(n, dtype=np.int64)
    rows, scores = _exact(keys, q64, ids, k)
    common = np.union1d(np.arange(500), rng.choice(n, SHARED_MIN_ROWS, replace=False))
    short = [np.union1d(common, rows[i]) for i in range(5)] + [rows[i] for i in range(5, 8)]
    hints = [np.isin(r, rows[i][: k // 2]) for i, r in enumerate(short)]
    for kw in ({}, {"likely": hints}, {"threads": 1}):
        got = canonical_topk(keys, short, q64, ids, k, **kw)
        np.testing.assert_array_equal(got[0], rows)
        np.testing.assert_array_equal(got[1], scores)


def test_near_copies_scored_against_their_centre_stay_exact():
    """Thousands of near-copies of one key (standstill keys): scores apart by less than a
    float32 ulp, so the K-th is decided by ties broken by id. Their shared float32 pass scores
    ``k − centre``; the rows it drops must be exactly those that cannot reach the K-th."""
    rng = np.random.default_rng(42)
    n, d, k = 6000, 64, 40
    keys = _unit(rng, n, d)
    base = _unit(rng, 1, d)[0]
    for spread, lo in ((1e-8, 0), (1e-6, 2500), (1e-4, 5000)):
        m = 2500 if spread < 1e-4 else 1000
        near = base + spread * rng.standard_normal((m, d))
        keys[lo : lo + m] = near / np.linalg.norm(near, axis=1, keepdims=True)
    q = np.stack([base + s * rng.standard_normal(d) for s in (0, 1e-8, 1e-6, 1e-4)])
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    q64 = q.astype(np.float64)
    ids = rng.permutation(n).astype(np.int64)
    rows, scores = _exact(keys, q64, ids, k)
    short = [np.arange(6000)[rng.random(n) < 0.9] for _ in range(4)]
    short = [np.union1d(r, rows[i]) for i, r in enumerate(short)]
    assert len(np.unique(scores)) < 4 * k  # ties in the float32 scores decide the order
    for kw in ({}, {"threads": 1}):
        got = canonical_topk(keys, short, q64, ids, k, **kw)
        np.testing.assert_array_equal(got[0], rows)
        np.testing.assert_array_equal(got[1], scores)
    halves = [np.union1d(np.arange(3000) + 3000 * i, rows[i]) for i in range(2)]
    got = canonical_topk(keys, halves, q64[:2], ids, k)  # long but apart: each on its own
    np.testing.assert_array_equal(got[0], rows[:2])
    np.testing.assert_array_equal(got[1], scores[:2])
    for i in range(4):  # one at a time: the same centred prefilter, for a single shortlist
        got = canonical_topk(keys, short[i : i + 1], q64[i : i + 1], ids, k)
        np.testing.assert_array_equal(got[0], rows[i : i + 1])
        np.testing.assert_array_equal(got[1], scores[i : i + 1])


def test_rows_far_from_their_centre_keep_a_wide_bound():
    """Rows on a ring around the query (all at one angle from it, in different directions),
    their scores tied to within float32's error, in shortlists padded with random rows: the
    centre of such a union lies far from the ring, so the ring's float32 estimates are only as
    good as a unit key's and their bounds must say so."""
    rng = np.random.default_rng(42)
    n, d, k, m = 6000, 4096, 30, 2600
    q = _unit(rng, 1, d)[0].astype(np.float64)
    v = rng.standard_normal((m, d))
    v -= np.outer(v @ q, q)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    theta = 0.3 + 1e-7 * rng.standard_normal((m, 1))
    keys = _unit(rng, n, d)
    ring = np.cos(theta) * q + np.sin(theta) * v
    keys[:m] = (ring / np.linalg.norm(ring, axis=1, keepdims=True)).astype(np.float32)
    qs = np.stack([q, q + 1e-7 * rng.standard_normal(d)])
    q64 = (qs / np.linalg.norm(qs, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)
    ids = np.arange(n, dtype=np.int64)
    rows, scores = _exact(keys, q64, ids, k)
    short = [np.union1d(np.arange(m + 2400), rows[i]) for i in range(2)]
    for b in (2, 1):
        got = canonical_topk(keys, short[:b], q64[:b], ids, k)
        np.testing.assert_array_equal(got[0], rows[:b])
        np.testing.assert_array_equal(got[1], scores[:b])
