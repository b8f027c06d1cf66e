"""Baseline query producers: oracle, constant velocity, constant turn rate, medoid, random."""

import numpy as np
import pytest

import trajmem
from trajmem.encoders import CoordinateEncoder, FourierEncoder
from trajmem.producers import (
    ConstantTurnRateProducer,
    ConstantVelocityProducer,
    MedoidProducer,
    OracleProducer,
    QueryProducer,
    RandomProducer,
    constant_turn_rate,
    constant_velocity,
)


def test_constant_velocity_and_turn_rate_by_hand():
    hist = np.zeros((2, 4, 3))
    hist[:, :, 0] = [-15.0, -10.0, -5.0, 0.0]  # 10 m/s straight
    cv = constant_velocity(hist)
    np.testing.assert_allclose(cv[0, :, 0], 5.0 * np.arange(1, 9), atol=1e-5)
    np.testing.assert_allclose(constant_turn_rate(hist), cv, atol=1e-5)
    hist[1, -2, 2] = -0.1  # heading rose by 0.1 rad over the last 0.5 s: 0.2 rad/s to the left
    ct = constant_turn_rate(hist, speed=np.array([10.0, 10.0]))
    w, t = 0.2, 4.0
    np.testing.assert_allclose(
        ct[1, -1], [10 / w * np.sin(w * t), 10 / w * (1 - np.cos(w * t)), w * t], atol=1e-4
    )
    assert ct[1, -1, 1] > 0  # left is +y


def test_medoid_is_the_cosine_medoid_without_an_n_by_n_matrix(synth_set):
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:800], enc, progress=False)
    prod = MedoidProducer(mem)
    k = mem.keys.astype(np.float64)
    assert prod.row == int(np.argmax((k @ k.T).sum(1)))
    res = mem.search(prod.produce(synth_set), 1)
    assert (res.ids[:, 0] == prod.id).all() and len(res) == len(synth_set)


def test_producers_are_query_producers_and_ranked_sensibly(synth_set):
    enc = CoordinateEncoder()
    mem = trajmem.TrajectoryMemory.build(synth_set.future, enc, progress=False)
    held = trajmem.synth.generate(200, seed=11)
    ade = {}
    for p in (
        OracleProducer(enc),
        ConstantVelocityProducer(enc),
        ConstantTurnRateProducer(enc),
        MedoidProducer(mem),
        RandomProducer(mem),
    ):
        assert isinstance(p, QueryProducer)
        res = mem.search(p.produce(held), 10)
        ade[p.name] = trajmem.stats.candidate_stats(res, held.future, ks=(10,))["minADE@10"]
    assert ade["oracle"] < ade["constant_turn_rate"] < ade["medoid"]
    assert ade["oracle"] < ade["constant_velocity"] < ade["random"]


def test_random_producer_is_seeded(synth_set):
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:300], enc, progress=False)
    a = RandomProducer(mem, seed=42).produce(50).latents
    b = RandomProducer(mem, seed=42).produce(50).latents
    np.testing.assert_array_equal(a, b)


def test_bad_histories():
    with pytest.raises(trajmem.errors.ShapeError, match="history"):
        constant_turn_rate(np.zeros((3, 1, 3)))
    with pytest.raises(trajmem.errors.ShapeError, match="speed"):
        constant_velocity(np.zeros((3, 4, 3)), speed=np.zeros(2))
    with pytest.raises(trajmem.errors.ConfigError, match="batch"):
        MedoidProducer(
            trajmem.TrajectoryMemory.build(np.zeros((2, 8, 3)), FourierEncoder(), progress=False)
        ).produce(object())
