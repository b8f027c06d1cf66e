"""Exact search against scikit-learn's brute-force cosine neighbours and FAISS's IndexFlatIP."""

import numpy as np
import pytest

import trajmem
from trajmem.data import split_by_log
from trajmem.encoders import CoordinateEncoder, FourierEncoder

faiss = pytest.importorskip("faiss", reason="faiss-cpu (the 'faiss' extra) is not installed")
neighbors = pytest.importorskip("sklearn.neighbors", reason="scikit-learn is not installed")


def check_against_peers(mem: trajmem.TrajectoryMemory, q: np.ndarray, fingerprint: str, k: int):
    res = mem.search(q, k, fingerprint=fingerprint)
    qk = mem.query_keys(q, fingerprint=fingerprint)
    # scikit-learn: brute-force cosine distance on the raw (normalised) keys
    nn = neighbors.NearestNeighbors(n_neighbors=k, metric="cosine", algorithm="brute").fit(mem.keys)
    dist, idx = nn.kneighbors(qk)
    sk_scores, sk_ids = 1.0 - dist, mem.ids[idx]
    # FAISS: inner product on unit keys
    index = faiss.IndexFlatIP(mem.dim)
    index.add(mem.keys)
    fa_scores, fa_rows = index.search(qk, k)
    exact = (mem.keys.astype(np.float64) @ qk.astype(np.float64).T).T
    for peer_scores, peer_ids in ((sk_scores, sk_ids), (fa_scores, mem.ids[fa_rows])):
        np.testing.assert_allclose(res.scores, peer_scores, atol=1e-6)
        for b in range(len(q)):
            s = np.sort(exact[b])[::-1][: k + 1]
            gaps = np.abs(np.diff(s))
            # a rank is determined where the exact score is >1e-6 from both neighbours
            sep = np.ones(k, bool)
            sep[1:] &= gaps[: k - 1] > 1e-6
            sep &= gaps[:k] > 1e-6 if len(gaps) >= k else np.r_[gaps > 1e-6, True][:k]
            np.testing.assert_array_equal(res.ids[b][sep], peer_ids[b][sep])
    return res


def test_random_keys():
    rng = np.random.default_rng(42)
    keys = rng.standard_normal((3000, 256)).astype(np.float32)
    traj = np.zeros((3000, 8, 3), np.float32)
    mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint="fp", latent_shape=(8, 32))
    q = rng.standard_normal((20, 256)).astype(np.float32)
    check_against_peers(mem, q, "fp", 50)


@pytest.mark.parametrize("encoder", [FourierEncoder(), CoordinateEncoder()], ids=repr)
def test_synth_trajectories(encoder):
    memset = trajmem.synth.generate(4000, seed=42)
    queries = trajmem.synth.generate(30, seed=7)
    mem = trajmem.TrajectoryMemory.build(memset.future, encoder, progress=False)
    check_against_peers(mem, encoder.encode(queries.future), encoder.fingerprint, 100)


@pytest.mark.parametrize("encoder", [FourierEncoder(), CoordinateEncoder()], ids=repr)
def test_real_windows(windows, encoder):
    train, test = split_by_log(windows.log_keys, groups=windows.source)
    mem = trajmem.TrajectoryMemory.build(
        windows.future[train], encoder, metadata=windows.subset(train).metadata(), progress=False
    )
    q = encoder.encode(windows.future[test[::10]])
    res = check_against_peers(mem, q, encoder.fingerprint, 300)
    assert res.k == 300


def test_knn_function_matches_memory_search():
    rng = np.random.default_rng(42)
    keys = rng.standard_normal((500, 24)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    q = keys[:5] + 0.01 * rng.standard_normal((5, 24)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    res = trajmem.knn(q, keys, 10)
    ids, scores = res.ids, res.scores
    mem = trajmem.TrajectoryMemory.from_keys(
        keys, np.zeros((500, 8, 3)), fingerprint="f", latent_shape=(8, 3)
    )
    res = mem.search(q, 10, fingerprint="f")
    np.testing.assert_array_equal(ids, res.ids)
    np.testing.assert_array_equal(scores, res.scores)
