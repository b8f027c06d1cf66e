"""Bit-identical results across BLAS threads, chunk sizes and concurrent callers."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import trajmem
from trajmem.encoders import FourierEncoder


@pytest.fixture(scope="module")
def memory_and_queries():
    enc = FourierEncoder()
    s = trajmem.synth.generate(6000, seed=42)
    # duplicate a block of rows so exact ties straddle chunk boundaries
    traj = np.concatenate([s.future, s.future[:500]])
    mem = trajmem.TrajectoryMemory.build(traj, enc, progress=False)
    q = trajmem.synth.generate(48, seed=3)
    return mem, trajmem.Query(enc.encode(q.future), enc.fingerprint)


def same(a, b):
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)


def test_blas_threads_do_not_change_results(memory_and_queries):
    mem, q = memory_and_queries
    with threadpool_limits(1):
        one = mem.search(q, 300)
    with threadpool_limits(2):
        two = mem.search(q, 300)
    same(one, two)


@pytest.mark.parametrize("chunk", [1, 97, 1024, 4096, 10_000])
def test_chunk_size_does_not_change_results(memory_and_queries, chunk):
    mem, q = memory_and_queries
    same(mem.search(q, 300), mem.search(q, 300, chunk_rows=chunk))


def test_single_queries_equal_the_batch(memory_and_queries):
    mem, q = memory_and_queries
    batch = mem.search(q, 50)
    for b in range(0, len(q), 7):
        one = mem.search(trajmem.Query(q.latents[b : b + 1], q.fingerprint), 50)
        np.testing.assert_array_equal(one.ids[0], batch.ids[b])
        np.testing.assert_array_equal(one.scores[0], batch.scores[b])


def test_sixteen_threads_equal_serial(memory_and_queries):
    mem, q = memory_and_queries
    parts = [trajmem.Query(q.latents[i : i + 3], q.fingerprint) for i in range(0, len(q), 3)]
    serial = [mem.search(p, 100) for p in parts]
    with ThreadPoolExecutor(16) as ex:
        concurrent = list(ex.map(lambda p: mem.search(p, 100), parts * 2))
    for a, b in zip(serial * 2, concurrent):
        same(a, b)


def test_search_while_adding(memory_and_queries):
    mem0, q = memory_and_queries
    mem = trajmem.TrajectoryMemory.from_keys(
        mem0.keys, mem0.trajectories, fingerprint=mem0.fingerprint, latent_shape=mem0.latent_shape
    )
    enc = FourierEncoder()
    extra = trajmem.synth.generate(400, seed=11).future
    expected_before = mem.search(q, 20)

    def add_rows():
        for i in range(0, 400, 50):
            mem.add(extra[i : i + 50], enc, progress=False)

    with ThreadPoolExecutor(4) as ex:
        fut = ex.submit(add_rows)
        results = [ex.submit(mem.search, q, 20) for _ in range(8)]
        fut.result()
        results = [r.result() for r in results]
    assert len(mem) == len(mem0) + 400
    full = mem.search(q, 20)
    for r in results:  # each search saw one consistent snapshot: before, between or after
        assert (r.scores[:, -1] <= full.scores[:, -1]).all()
        assert (r.scores[:, -1] >= expected_before.scores[:, -1]).all()


def test_canonical_rescore_refuses_short_or_foreign_shortlists():
    from trajmem.errors import ConfigError
    from trajmem.index import canonical_topk

    keys = np.eye(8, dtype=np.float32)
    q = keys[:3].astype(np.float64)
    with pytest.raises(ConfigError, match="3 distinct rows for query 1, fewer than k=4"):
        canonical_topk(keys, [np.arange(6), np.array([0, 1, 2, 2]), np.arange(6)], q, np.arange(8), 4)
    with pytest.raises(ConfigError, match="row 8, outside the memory's 8 rows"):
        canonical_topk(keys, [np.arange(6), np.arange(3, 9), np.arange(6)], q, np.arange(8), 4)
