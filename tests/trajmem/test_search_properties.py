"""Ranking invariants of exact search (property-based)."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

import trajmem
from tests.strategies import FP, memory_case


def search(mem, q, k, **kw):
    return mem.search(trajmem.Query(q, FP), k, **kw)


@given(memory_case())
def test_scores_descending_ties_by_id(case):
    mem, q, k = case
    res = search(mem, q, k)
    assert res.ids.shape == res.scores.shape == (len(q), k)
    for ids, sc in zip(res.ids, res.scores):
        assert (np.diff(sc) <= 0).all()
        tie = np.diff(sc) == 0
        assert (np.diff(ids)[tie] > 0).all()
        assert len(set(ids.tolist())) == k


@given(memory_case())
def test_scores_are_canonical_float64(case):
    mem, q, k = case
    res = search(mem, q, k)
    qn = mem.query_keys(trajmem.Query(q, FP)).astype(np.float64)
    expect = np.einsum("bkd,bd->bk", mem.keys[res.rows].astype(np.float64), qn).astype(np.float32)
    np.testing.assert_array_equal(res.scores, expect)
    # and it really is the exact top-k: nothing outside scores above the k-th
    full = (mem.keys.astype(np.float64) @ qn.T).T.astype(np.float32)
    for b in range(len(q)):
        outside = np.setdiff1d(np.arange(len(mem)), res.rows[b])
        if len(outside):
            assert full[b, outside].max() <= res.scores[b, -1]


@given(memory_case())
def test_topk_is_prefix_of_topk_plus_one(case):
    mem, q, k = case
    if k == len(mem):
        k -= 1
    if k < 1:
        return
    a, b = search(mem, q, k), search(mem, q, k + 1)
    np.testing.assert_array_equal(a.ids, b.ids[:, :k])
    np.testing.assert_array_equal(a.scores, b.scores[:, :k])


@given(memory_case(), st.floats(1e-3, 1e3))
def test_positive_rescaling_of_query_changes_nothing(case, c):
    mem, q, k = case
    a = search(mem, q, k)
    b = search(mem, (q.astype(np.float64) * c), k)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)


@given(memory_case(), st.randoms(use_true_random=False))
def test_permuting_rows_with_ids_changes_nothing(case, rnd):
    mem, q, k = case
    perm = np.arange(len(mem))
    rnd.shuffle(perm)
    other = trajmem.TrajectoryMemory.from_keys(
        mem.keys[perm],
        mem.trajectories[perm],
        fingerprint=FP,
        latent_shape=mem.latent_shape,
        ids=mem.ids[perm],
        metadata={c: v[perm] for c, v in mem.metadata.items()},
    )
    a, b = search(mem, q, k), search(other, q, k)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)


@given(memory_case(), memory_case())
def test_adding_rows_never_removes_a_better_candidate(case, extra_case):
    mem, q, k = case
    extra, _, _ = extra_case
    if extra.latent_shape != mem.latent_shape:
        return
    before = search(mem, q, k)
    big = trajmem.TrajectoryMemory.from_keys(
        mem.keys,
        mem.trajectories,
        fingerprint=FP,
        latent_shape=mem.latent_shape,
        ids=mem.ids,
        metadata=mem.metadata,
    )
    big.add_keys(extra.keys, extra.trajectories, fingerprint=FP, metadata=extra.metadata)
    after = search(big, q, k)
    assert (after.scores[:, -1] >= before.scores[:, -1]).all()
    for b in range(len(q)):
        better = before.ids[b][before.scores[b] > after.scores[b, -1]]
        assert set(better.tolist()) <= set(after.ids[b].tolist())


@given(memory_case(), st.data())
def test_exclusions_never_return_an_excluded_row(case, data):
    mem, q, k = case
    b = len(q)
    logs = np.array([data.draw(st.sampled_from(["0", "1", "2", "3", "9"])) for _ in range(b)])
    banned = data.draw(st.lists(st.sampled_from(mem.ids.tolist()), max_size=len(mem)))
    exclude = {"log": logs, "ids": np.array(banned, dtype=np.int64)}
    avail = [int(((mem.metadata["log"] != logs[i]) & ~np.isin(mem.ids, banned)).sum()) for i in range(b)]
    if min(avail) < 1:
        try:
            search(mem, q, 1, exclude=exclude)
        except trajmem.errors.InvalidKError:
            return
        raise AssertionError("expected InvalidKError when exclusions leave nothing")
    kk = min(k, min(avail))
    res = search(mem, q, kk, exclude=exclude)
    for i in range(b):
        assert not np.isin(res.ids[i], banned).any()
        assert (res.metadata["log"][i] != logs[i]).all()
    # it is the exact top-k of the rows that remain
    for i in range(b):
        keep = (mem.metadata["log"] != logs[i]) & ~np.isin(mem.ids, banned)
        sub = trajmem.TrajectoryMemory.from_keys(
            mem.keys[keep],
            mem.trajectories[keep],
            fingerprint=FP,
            latent_shape=mem.latent_shape,
            ids=mem.ids[keep],
        )
        ref = search(sub, q[i : i + 1], kk)
        np.testing.assert_array_equal(ref.ids[0], res.ids[i])
        np.testing.assert_array_equal(ref.scores[0], res.scores[i])


@given(memory_case(), st.integers(1, 50))
def test_results_do_not_depend_on_chunk_size(case, chunk):
    mem, q, k = case
    a = search(mem, q, k)
    b = search(mem, q, k, chunk_rows=chunk)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
