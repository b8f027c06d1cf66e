"""Exact search against scikit-learn's brute-force cosine neighbours and FAISS's IndexFlatIP."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 8), width=st.floats(0.5, 20.0))
def test_where_ranges_equal_brute_force_on_every_index(seed, k, width):
    """``where={"speed0": (lo, hi)}`` with per-query bounds returns exactly the top-k of the rows
    inside each query's range, scores canonical, on the flat, reduced and torch indexes."""
    rng = np.random.default_rng(seed)
    n, d = 300, 16
    keys = rng.standard_normal((n, d)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    speed0 = rng.uniform(0, 30, n)
    mem = trajmem.TrajectoryMemory.from_keys(
        keys, np.zeros((n, 8, 3)), fingerprint="f", latent_shape=(1, d), metadata={"speed0": speed0}
    )
    q = keys[:6] + 0.1 * rng.standard_normal((6, d)).astype(np.float32)
    centre = rng.uniform(0, 30, 6)
    lo, hi = centre - width, centre + width
    inside = (speed0[None] >= lo[:, None]) & (speed0[None] <= hi[:, None])
    if inside.sum(1).min() < k:
        with pytest.raises(trajmem.errors.InvalidKError, match="after exclusions"):
            mem.search(q, k, fingerprint="f", where={"speed0": (lo, hi)})
        return
    res = mem.search(q, k, fingerprint="f", where={"speed0": (lo, hi)})
    qk = mem.query_keys(q, fingerprint="f").astype(np.float64)
    for b in range(6):
        rows = np.flatnonzero(inside[b])
        s = (mem.keys[rows].astype(np.float64) @ qk[b]).astype(np.float32)
        want = rows[np.lexsort((rows, -s))[:k]]
        np.testing.assert_array_equal(res.ids[b], want)
    assert (res.metadata["speed0"] >= lo[:, None]).all() and (res.metadata["speed0"] <= hi[:, None]).all()
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        for spec in ("torch", "torch:bfloat16"):
            mem.add_index(spec, name=spec)
            got = mem.search(q, k, fingerprint="f", where={"speed0": (lo, hi)}, index=spec)
            np.testing.assert_array_equal(got.ids, res.ids)
            np.testing.assert_array_equal(got.scores, res.scores)
    mem.add_index("reduced", dim=8, alpha=float(n), directory=False)  # a shortlist of every row: exact
    np.testing.assert_array_equal(
        mem.search(q, k, fingerprint="f", where={"speed0": (lo, hi)}, index="reduced").ids, res.ids
    )


def test_where_names_its_bad_inputs():
    keys = np.eye(4, dtype=np.float32)
    mem = trajmem.TrajectoryMemory.from_keys(
        keys, np.zeros((4, 8, 3)), fingerprint="f", latent_shape=(1, 4),
        metadata={"v": np.arange(4.0), "log": np.array(list("abcd"))},
    )  # fmt: skip
    q = keys[:2]
    E = trajmem.errors
    for where, err, match in [
        ({"nope": (0, 1)}, E.MetadataError, "no such metadata column"),
        ({"log": (0, 1)}, E.MetadataError, "numeric column"),
        ({"v": 3}, E.MetadataError, r"\(lo, hi\)"),
        ({"v": (np.nan, 1)}, E.MetadataError, "NaN"),
        ({"v": (2, 1)}, E.MetadataError, "lo 2.0 > hi 1.0"),
        ({"v": (np.zeros(3), 1)}, E.ShapeError, r"\(2,\)"),
        ({"v": ("a", 1)}, E.MetadataError, "must be numbers"),
    ]:
        with pytest.raises(err, match=match):
            mem.search(q, 1, fingerprint="f", where=where)
    got = mem.search(q, 1, fingerprint="f", where={"v": (np.array([2.0, 0.0]), np.array([3.0, 0.5]))})
    assert got.ids[:, 0].tolist() == [2, 0]  # inside each query's own range, best by score
