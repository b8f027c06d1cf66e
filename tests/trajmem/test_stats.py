"""Candidate-set statistics and neighbour agreement on hand-made cases."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

import trajmem
from trajmem.encoders import CoordinateEncoder, FourierEncoder
from trajmem.stats import candidate_stats, nearest_by_ade, neighbour_agreement


def line(speed, lateral=0.0):
    t = np.arange(1, 9) * 0.5
    return np.stack([speed * t, np.full(8, lateral), np.zeros(8)], -1).astype(np.float32)


def test_candidate_stats_by_hand():
    mem_traj = np.stack([line(10), line(10, 1.0), line(5)])
    enc = CoordinateEncoder()
    mem = trajmem.TrajectoryMemory.build(mem_traj, enc, progress=False)
    gt = line(10, 0.25)[None]
    res = mem.search(trajmem.Query(enc.encode(gt), enc.fingerprint), 3)
    st = candidate_stats(res, gt, ks=(1, 3))
    ade = np.abs(res.trajectories[0, :, 0, 1] - 0.25)  # lateral offsets only, constant over time
    ade = np.where(res.trajectories[0, :, -1, 0] < 30, np.nan, ade)
    assert np.isclose(st["minADE@3"], 0.25, atol=1e-6)
    assert st["coverage@0.5m"] == 1.0
    assert st["minADE@1"] >= st["minADE@3"]


def test_nearest_by_ade_matches_brute_force():
    rng = np.random.default_rng(42)
    mem = rng.normal(size=(300, 8, 3)).astype(np.float32)
    q = rng.normal(size=(7, 8, 3)).astype(np.float32)
    rows, best = nearest_by_ade(mem, q, chunk=37)
    full = np.linalg.norm(q[:, None, :, :2] - mem[None, :, :, :2], axis=-1).mean(-1)
    np.testing.assert_array_equal(rows, full.argmin(1))
    np.testing.assert_allclose(best, full.min(1))


def test_neighbour_agreement_of_the_oracle_on_its_own_rows():
    s = trajmem.synth.generate(500, seed=42)
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    out = neighbour_agreement(mem, trajmem.Query(enc.encode(s.future[:50]), enc.fingerprint), s.future[:50])
    assert out["agreement"] == 1.0 and out["ade_min"] == 0.0 and out["excess_ade"] == 0.0
    held = trajmem.synth.generate(60, seed=5)
    out = neighbour_agreement(mem, trajmem.Query(enc.encode(held.future), enc.fingerprint), held.future)
    assert 0.0 <= out["agreement"] <= 1.0 and out["excess_ade"] >= 0.0
    assert out["ade_cosine_top1"] >= out["ade_min"]


def fake(cands, scores=None):
    cands = np.asarray(cands, np.float32)
    b, k = cands.shape[:2]
    sc = np.tile(np.linspace(1, 0.5, k, dtype=np.float32), (b, 1)) if scores is None else scores
    ids = np.arange(b * k).reshape(b, k)
    return trajmem.SearchResult(ids=ids, scores=sc, trajectories=cands, rows=ids, fingerprint="f")


def test_every_statistic_by_hand():
    # scene: ground truth 10 m/s straight; candidates: truth + 1 m left, truth, a duplicate of
    # the truth 5 cm off, and 5 m/s straight
    gt = line(10)
    c = np.stack([line(10, 1.0), line(10), line(10, 0.05), line(5)])[None]
    st = candidate_stats(fake(c), gt[None], ks=(1, 2, 4), radii=(0.5, 2.0), ego_speed=[10.0])
    assert np.isclose(st["minADE@1"], 1.0) and np.isclose(st["minADE@2"], 0.0) and st["minADE@4"] == 0.0
    assert np.isclose(st["minFDE@1"], 1.0)
    assert st["coverage@0.5m"] == 1.0 and st["best_rank_mean"] == 2.0
    assert np.isclose(st["margin_top1_top2"], 1 / 6, atol=1e-6) and np.isclose(st["margin_top1_topK"], 0.5)
    assert st["distinct"] == 3 and np.isclose(st["duplicate_share"], 0.25)  # the 5 cm copy merges
    first = [np.hypot(5, 1) / 0.5, 10.0, np.hypot(5, 0.05) / 0.5, 5.0]  # first-step speeds
    assert np.isclose(st["speed_mismatch"], np.mean(np.abs(np.array(first) - 10.0)), atol=1e-4)
    assert st["outside_comfort"] == 0.0
    # pairwise ADE: the mean over the 12 ordered pairs of distinct candidates
    pair = np.linalg.norm(c[0][:, None, :, :2] - c[0][None, :, :, :2], axis=-1).mean(-1)
    assert np.isclose(pair[0, 1], 1.0) and np.isclose(pair[1, 3], np.mean(np.arange(1, 9) * 2.5))
    assert np.isclose(st["pairwise_ade"], pair.sum() / 12)
    harsh = np.stack([line(10), line(10)])[None].copy()
    harsh[0, 1, 1:, 0] = harsh[0, 1, 0, 0]  # stops dead after 0.5 s: far beyond comfort
    assert candidate_stats(fake(harsh), gt[None], ks=(1,))["outside_comfort"] == 0.5


@given(st.integers(0, 1000))
def test_min_ade_is_non_increasing_in_k(seed):
    s = trajmem.synth.generate(300, seed=seed)
    enc = CoordinateEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    held = trajmem.synth.generate(10, seed=seed + 1)
    res = mem.search(trajmem.Query(enc.encode(held.future), enc.fingerprint), 100)
    stt = candidate_stats(res, held.future, ks=(1, 5, 10, 50, 100))
    vals = [stt[f"minADE@{k}"] for k in (1, 5, 10, 50, 100)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def test_oracle_retrieves_the_exact_trajectory_in_memory(windows):
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(windows.future, enc, progress=False)
    pick = np.arange(0, len(windows), 97)
    res = mem.search(trajmem.Query(enc.encode(windows.future[pick]), enc.fingerprint), 1)
    np.testing.assert_array_equal(res.trajectories[:, 0], windows.future[pick])
