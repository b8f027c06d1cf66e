"""Candidate-set statistics and neighbour agreement on hand-made cases."""

import numpy as np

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
