"""TrajectoryMemory construction, results and the oracle."""

import numpy as np

import trajmem
from trajmem.encoders import CoordinateEncoder, FourierEncoder


def test_build_search_roundtrip(synth_set):
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(
        synth_set.future,
        enc,
        metadata={"scenario": synth_set.scenario, "log": synth_set.log},
        progress=False,
    )
    assert len(mem) == len(synth_set) and mem.dim == 8 * 32
    assert mem.fingerprint == enc.fingerprint and mem.encoder_config == enc.config()
    res = mem.search(trajmem.Query(enc.encode(synth_set.future[:10]), enc.fingerprint), k=5)
    assert res.ids.dtype == np.int64 and res.scores.dtype == np.float32
    assert res.trajectories.shape == (10, 5, 8, 3)
    assert res.metadata["scenario"].shape == (10, 5)
    # the oracle finds the trajectory itself (or an identical one) first
    np.testing.assert_array_equal(res.trajectories[:, 0], synth_set.future[:10])
    one = res[3]
    assert len(one) == 5 and one.metadata["log"].shape == (5,)
    assert len(list(res)) == 10


def test_two_channel_trajectories_are_accepted(synth_set):
    enc = CoordinateEncoder()
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:100, :, :2], enc, progress=False)
    assert mem.trajectories.shape == (100, 8, 3)


def test_exact_dedup_keeps_counts_and_first_ids():
    base = trajmem.synth.generate(50, seed=42).future
    traj = np.concatenate([base, base[:10], base[:3]])
    ids = np.arange(100, 100 + len(traj))
    mem = trajmem.TrajectoryMemory.build(traj, FourierEncoder(), ids=ids, dedup="exact", progress=False)
    distinct = len(np.unique(traj.reshape(len(traj), -1), axis=0))
    assert len(mem) == distinct
    assert mem.counts.sum() == len(traj)
    first = {tuple(traj[i].ravel()): ids[i] for i in range(len(traj) - 1, -1, -1)}
    for i, row in zip(mem.ids, mem.trajectories):
        assert first[tuple(row.ravel())] == i
    res = mem.search(trajmem.Query(FourierEncoder().encode(base[:2]), mem.fingerprint), 3)
    assert res.counts.shape == (2, 3)


def test_add_continues_ids_and_matches_one_build(synth_set):
    enc = FourierEncoder()
    a = trajmem.TrajectoryMemory.build(synth_set.future[:1000], enc, progress=False)
    a.add(synth_set.future[1000:], enc, progress=False)
    b = trajmem.TrajectoryMemory.build(synth_set.future, enc, progress=False)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.keys, b.keys)
    q = trajmem.Query(enc.encode(synth_set.future[:7] + 0.3), enc.fingerprint)
    ra, rb = a.search(q, 40), b.search(q, 40)
    np.testing.assert_array_equal(ra.ids, rb.ids)
    np.testing.assert_array_equal(ra.scores, rb.scores)


def test_exclude_own_log(synth_set):
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(
        synth_set.future, enc, metadata={"log": synth_set.log}, progress=False
    )
    q = trajmem.Query(enc.encode(synth_set.future[:20]), enc.fingerprint)
    res = mem.search(q, 10, exclude={"log": synth_set.log[:20]})
    assert (res.metadata["log"] != synth_set.log[:20, None]).all()
    res = mem.search(q, 10, exclude={"ids": [0, 1, 2]})
    assert not np.isin(res.ids, [0, 1, 2]).any()
    per_query = [np.array([i]) for i in range(20)]
    res = mem.search(q, 10, exclude={"ids": per_query})
    assert (res.ids[:, 0] != np.arange(20)).all()


def test_unchecked_bare_array(synth_set):
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:200], enc, progress=False)
    lat = enc.encode(synth_set.future[:2])
    a = mem.search(lat, 5, unchecked=True)
    b = mem.search(lat, 5, fingerprint=enc.fingerprint)
    c = mem.search(lat[0], 5, fingerprint=enc.fingerprint)  # one query (T, D)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(c.ids[0], b.ids[0])
    flat = mem.search(lat.reshape(2, -1), 5, fingerprint=enc.fingerprint)  # (B, T*D) keys
    np.testing.assert_array_equal(flat.ids, b.ids)


def test_oracle_and_constant_velocity_producers(synth_set):
    from trajmem.producers import ConstantVelocityProducer, OracleProducer

    enc = CoordinateEncoder()
    mem = trajmem.TrajectoryMemory.build(synth_set.future, enc, progress=False)
    held = trajmem.synth.generate(100, seed=5)
    oracle = mem.search(OracleProducer(enc).produce(held), 10)
    cv = mem.search(ConstantVelocityProducer(enc).produce(held), 10)
    s_or = trajmem.stats.candidate_stats(oracle, held.future, ks=(1, 10))
    s_cv = trajmem.stats.candidate_stats(cv, held.future, ks=(1, 10))
    assert s_or["minADE@1"] < s_cv["minADE@1"]
    assert s_or["minADE@10"] <= s_or["minADE@1"]
