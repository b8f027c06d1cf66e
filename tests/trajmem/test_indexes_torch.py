"""The torch indexes (one class per algorithm): bit-identical to numpy, tensors in and out of
the memory's own search, bf16 as an opt-in shortlist stage, clear device and input errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConfigError, FingerprintMismatchError, MissingFingerprintError, ZeroNormError
from trajmem.index.reduced import recall_at_k

torch = pytest.importorskip("torch", reason="the torch backend needs the torch extra")


@pytest.fixture(scope="module")
def real(windows):
    tr, te = trajmem.data.split_by_log(windows.log_keys, groups=windows.source)
    enc = FourierEncoder()
    ids = np.random.default_rng(42).permutation(len(tr)) * 7 + 5
    mem = trajmem.TrajectoryMemory.build(
        windows.future[tr], enc, ids=ids, metadata={"log": windows.log_keys[tr]}, progress=False
    )
    q = trajmem.Query(enc.encode(windows.future[te]), enc.fingerprint)
    return mem, q, mem.search(q, 300)


def test_torch_float32_is_bit_identical_to_numpy(real):
    mem, q, exact = real
    mem.add_index("torch", name="torch32")
    res = mem.search(q, 300, index="torch32")
    np.testing.assert_array_equal(res.ids, exact.ids)
    np.testing.assert_array_equal(res.scores, exact.scores)
    out = mem.search(torch.from_numpy(q.latents), 300, fingerprint=q.fingerprint, index="torch32")
    assert isinstance(out.ids, torch.Tensor) and out.ids.dtype == torch.int64
    assert out.scores.dtype == torch.float32 and out.ids.device.type == "cpu"
    assert isinstance(out.trajectories, torch.Tensor) and isinstance(out.rows, torch.Tensor)
    np.testing.assert_array_equal(out.ids.numpy(), exact.ids)
    np.testing.assert_array_equal(out.scores.numpy(), exact.scores)
    # keys as queries (already unit) give the same answer as latents
    keys = torch.from_numpy(mem.query_keys(q))
    got = mem.search(keys, 300, unchecked=True, index="torch32")
    np.testing.assert_array_equal(got.ids.numpy(), exact.ids)


def test_torch_exclusions_match_numpy(real, windows):
    mem, q, _ = real
    _, te = trajmem.data.split_by_log(windows.log_keys, groups=windows.source)
    logs = np.array(mem.metadata["log"][: len(te)])  # query b excludes one training log
    mem.add_index("torch", name="torch-ex")
    a = mem.search(q, 50, exclude={"log": logs, "ids": mem.ids[:3]})
    b = mem.search(q, 50, exclude={"log": logs, "ids": mem.ids[:3]}, index="torch-ex")
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)


def test_torch_reduced_matches_numpy_reduced(real):
    mem, q, exact = real
    mem.add_index("reduced", name="red", dim=64, alpha=4.0, directory=False)
    mem.add_index("torch:reduced", name="tred", dim=64, alpha=4.0)
    a = mem.search(q, 300, index="red")
    b = mem.search(torch.from_numpy(q.latents), 300, fingerprint=q.fingerprint, index="tred")
    assert recall_at_k(b.ids.numpy(), exact.ids) >= 0.999
    same = [np.array_equal(x, y) for x, y in zip(a.ids, b.ids.numpy())]
    assert np.mean(same) >= 0.99


def test_bf16_shortlist_then_canonical_rescore(real):
    mem, q, exact = real
    idx = mem.add_index("torch:bfloat16", name="bf16")
    if idx.precision == "bfloat16":  # bf16 rows and sample rows, and one float32 norm per row
        assert idx.nbytes == (len(mem) + min(4096, len(mem))) * (mem.dim + 32) * 2 + len(mem) * 4
    else:  # a CPU that would emulate bf16: the flat scan of the memory's own keys, no copy
        assert idx.nbytes == 0 and "the flat index's" in repr(idx)
    res = mem.search(q, 300, index="bf16")
    np.testing.assert_array_equal(res.ids, exact.ids)  # its certificate keeps the true top-K
    np.testing.assert_array_equal(res.scores, exact.scores)
    wide = mem.search(q, 300, index="bf16", params={"alpha": 2.0})
    np.testing.assert_array_equal(wide.ids, exact.ids)
    lone = trajmem.Query(q.latents[3:4], q.fingerprint)  # one query takes a matrix-vector product
    np.testing.assert_array_equal(mem.search(lone, 300, index="bf16").ids, exact.ids[3:4])
    qk = mem.query_keys(q).astype(np.float64)
    expect = np.einsum("bkd,bd->bk", mem.keys[res.rows].astype(np.float64), qk).astype(np.float32)
    np.testing.assert_array_equal(res.scores, expect)  # scores are canonical, never bf16


def test_projected_bf16_shortlist_is_exact_too(real):
    """bf16 coordinates in a principal basis of dim < d, each row's residual bounding what the
    projection leaves out: the same ids and scores as exact search."""
    mem, q, exact = real
    dim = mem.dim // 4
    idx = mem.add_index("torch:bfloat16-pca", name="bf16-proj", dim=dim)
    assert idx.scan.shape == (len(mem), dim + 32)
    basis = idx.basis.numpy()
    np.testing.assert_allclose(basis.T @ basis, np.eye(dim), atol=1e-12)
    # each stored residual bounds the true one: ‖(k − μ) − V Vᵀ(k − μ)‖
    c = mem.keys[:50].astype(np.float64) - mem.keys.astype(np.float64).mean(0)
    true = np.linalg.norm(c - (c @ basis) @ basis.T, axis=1)
    assert (idx._resid[:50].numpy() >= true).all()
    size = 2 if idx.precision == "bfloat16" else 4  # float32 where this CPU would emulate bf16
    assert (
        idx.nbytes == (len(mem) + min(4096, len(mem))) * (dim + 32) * size + len(mem) * 8 + mem.dim * dim * 8
    )
    res = mem.search(q, 300, index="bf16-proj")
    np.testing.assert_array_equal(res.ids, exact.ids)
    np.testing.assert_array_equal(res.scores, exact.scores)
    lone = trajmem.Query(q.latents[3:4], q.fingerprint)
    np.testing.assert_array_equal(mem.search(lone, 300, index="bf16-proj").ids, exact.ids[3:4])
    for bad in (0, mem.dim, 2.5, True):
        with pytest.raises(ConfigError, match="dim must be"):
            mem.add_index("torch:bfloat16-pca", name="x", dim=bad)
    with pytest.raises(ConfigError, match=r"takes no build parameter \['dim'\]"):
        mem.add_index("torch", name="x", dim=8)


def test_a_tiny_projection_still_keeps_the_true_top_k(real):
    """A 4-dimensional projection leaves most of each score to the residual bound: the
    shortlists grow (towards the whole memory) but never lose a true top-K row."""
    mem, q, exact = real
    mem.add_index("torch:bfloat16-pca", name="bf16-4", dim=4)
    res = mem.search(q, 30, index="bf16-4")
    np.testing.assert_array_equal(res.ids, exact.ids[:, :30])
    np.testing.assert_array_equal(res.scores, exact.scores[:, :30])


def test_a_loose_projection_scans_the_keys_for_a_batch_and_stays_exact(real):
    """Where the certified shortlists of a batch would re-score as many rows as the memory
    holds (the residual bound of a 4-d projection keeps most rows), the batch goes through
    the flat scan of the memory's own keys instead; one query keeps the projected path, and
    an 8-d projection of keys that live in 8 dimensions keeps it for the batch too. Results
    equal exact search on every path, and the estimate that decides is close to the truth."""
    mem, q, exact = real
    idx = mem.add_index("torch:bfloat16-pca", name="p4-batch", dim=4)
    res = mem.search(q, 30, index="p4-batch")
    assert idx.paths == {"flat": 1}
    np.testing.assert_array_equal(res.ids, exact.ids[:, :30])
    np.testing.assert_array_equal(res.scores, exact.scores[:, :30])
    lone = trajmem.Query(q.latents[3:4], q.fingerprint)
    np.testing.assert_array_equal(mem.search(lone, 30, index="p4-batch").ids, exact.ids[3:4, :30])
    assert idx.paths == {"flat": 1, "projected": 1}
    rng = np.random.default_rng(42)
    low = rng.standard_normal((3000, 8)) @ rng.standard_normal((8, 64))
    keys = (low / np.linalg.norm(low, axis=1, keepdims=True)).astype(np.float32)
    m8 = trajmem.TrajectoryMemory.from_keys(keys, np.zeros((3000, 8, 3), np.float32), fingerprint="sha256:r8")
    tight = m8.add_index("torch:bfloat16-pca", name="p8", dim=8)
    qs = keys[:16] + 0.01 * rng.standard_normal((16, 64)).astype(np.float32)
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    got = m8.search(qs, 20, index="p8", fingerprint="sha256:r8")
    want = m8.search(qs, 20, fingerprint="sha256:r8")
    assert tight.paths == {"projected": 1}
    np.testing.assert_array_equal(got.ids, want.ids)
    np.testing.assert_array_equal(got.scores, want.scores)
    from trajmem.index.torch_index import _TorchIndex

    for ix, keys_q in ((idx, mem.query_keys(q)), (tight, qs)):
        truth = sum(len(r) for r in _TorchIndex.shortlists(ix, keys_q, 20))
        est = ix._expected_rows(torch.as_tensor(keys_q), 20)
        assert 0.5 * truth <= est <= 2 * truth + len(keys_q) * 20


def test_residual_bound_holds_where_cauchy_schwarz_is_tight():
    """Keys in a 4-d subspace, and 30 of them leaning along one more direction e; queries lean
    along e too. A 4-d projection misses exactly that shared lean, which the residual bound
    ‖r_q‖·‖r_k‖ then equals: the leaning keys must stay in the shortlist and win."""
    rng = np.random.default_rng(42)
    n, d, k = 2000, 32, 20
    u = np.zeros((n, d))
    u[:, :4] = rng.standard_normal((n, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    lean = np.zeros(n)
    lean[rng.choice(n, 30, replace=False)] = 0.35
    keys = u * np.sqrt(1 - lean**2)[:, None]
    keys[:, d - 1] = lean
    keys = keys.astype(np.float32)
    q = np.zeros((8, d))
    q[:, :4] = rng.standard_normal((8, 4))
    q[:, :4] /= np.linalg.norm(q[:, :4], axis=1, keepdims=True)
    q = q * np.sqrt(1 - 0.35**2)
    q[:, d - 1] = 0.35
    q = q.astype(np.float32)
    mem = trajmem.TrajectoryMemory.from_keys(keys, np.zeros((n, 8, 3)), fingerprint="f", latent_shape=(1, d))
    mem.add_index("torch:bfloat16-pca", name="p4", dim=4)
    got = mem.search(torch.from_numpy(q), k, unchecked=True, index="p4")
    exact = (keys.astype(np.float64) @ q.astype(np.float64).T).astype(np.float32).T
    want = np.stack([np.lexsort((np.arange(n), -row))[:k] for row in exact])
    np.testing.assert_array_equal(got.rows.numpy(), want)
    assert np.isin(want, np.flatnonzero(lean)).any()  # the leaning keys are among the winners


def test_device_spec_and_query_errors(real):
    mem, q, _ = real
    with pytest.raises(ConfigError, match="unknown index 'torch:float16'"):
        mem.add_index("torch:float16", name="x")
    with pytest.raises(ConfigError, match="unknown device|not supported"):
        mem.add_index("torch", name="x", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA"):
            mem.add_index("torch", name="x", device="cuda")
    with pytest.raises(ConfigError, match="no search parameters"):
        mem.add_index("torch", name="t")
        mem.search(q, 5, index="t", params={"alpha": 2.0})
    lat = torch.from_numpy(q.latents)
    with pytest.raises(MissingFingerprintError):
        mem.search(lat, 5, index="t")
    with pytest.raises(FingerprintMismatchError):
        mem.search(lat, 5, fingerprint="0" * 64, index="t")
    with pytest.raises(ZeroNormError, match="zero-norm"):
        mem.search(torch.zeros(2, mem.dim), 5, unchecked=True, index="t")
    bad = lat.clone()
    bad[1, 0, 0] = float("nan")
    with pytest.raises(trajmem.errors.NonFiniteError, match=r"index \(1, 0\)"):
        mem.search(bad, 5, unchecked=True, index="t")
    with pytest.raises(trajmem.errors.ShapeError):
        mem.search(torch.ones(2, 7), 5, unchecked=True, index="t")
    with pytest.raises(trajmem.errors.InvalidKError):
        mem.search(lat, len(mem) + 1, unchecked=True, index="t")
    # a tensor query and its numpy twin: the same answer
    ints = torch.ones(2, mem.dim, dtype=torch.int64)
    a = mem.search(ints, 5, unchecked=True, index="t")
    np.testing.assert_array_equal(a.ids.numpy(), mem.search(ints.numpy(), 5, unchecked=True).ids)


def test_bf16_with_exclusions_matches_exact(real, windows):
    mem, q, _ = real
    _, te = trajmem.data.split_by_log(windows.log_keys, groups=windows.source)
    logs = np.array(mem.metadata["log"][: len(te)])
    mem.add_index("torch:bfloat16", name="bf16-ex")
    excl = {"log": logs, "ids": mem.ids[:3]}
    a = mem.search(q, 100, exclude=excl)
    b = mem.search(q, 100, exclude=excl, index="bf16-ex")
    assert recall_at_k(b.ids, a.ids) >= 0.999
    np.testing.assert_array_equal(b.scores[b.ids == a.ids], a.scores[b.ids == a.ids])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    n=st.integers(20, 200),
    k=st.integers(1, 20),
    spread=st.sampled_from([1e-6, 1e-4, 1e-2, 1.0]),
    offset=st.sampled_from([0.0, 0.3, -0.7]),
    seed=st.integers(0, 2**32 - 1),
)
def test_bf16_certificate_keeps_every_row_that_can_reach_the_kth(n, k, spread, offset, seed):
    """Whatever the true scores are within each row's error bound, and however the bf16 output
    rounded them, every row scoring at least the true K-th is kept (ties included)."""
    from trajmem.index.torch_index import _kept

    rng = np.random.default_rng(seed)
    k = min(k, n)
    # an offset far above the spread: the output's rounding to bf16 is then the larger error
    true = (offset + rng.normal(0.0, spread, n)).astype(np.float32)
    err = np.float32(spread) * rng.uniform(0.01, 2.0, n).astype(np.float32)
    # errors pushed to their extremes: either end of the interval, or anywhere in it
    push = rng.choice([-1.0, 1.0], n) * np.where(rng.random(n) < 0.7, 1.0, rng.random(n))
    x = (true + push * err).astype(np.float32)
    v = torch.from_numpy(x).to(torch.bfloat16).float()  # the output's own rounding
    keep, _ = _kept(v, torch.from_numpy(err), k, k)
    kth = np.sort(true)[::-1][k - 1]
    missed = (true >= kth) & ~keep.numpy()
    assert not missed.any(), f"rows {np.flatnonzero(missed)} reach the K-th but were dropped"


def test_bf16_certificate_allows_for_the_outputs_rounding():
    """Two scores 1e-6 apart, each within 2e-6 of what the matmul summed, fall on either side
    of a bf16 rounding boundary (0.2998046875): the better row comes out one bf16 step lower
    (2⁻⁹) and must still be kept."""
    from trajmem.index.torch_index import _kept

    mid = 0.2998046875
    x = torch.tensor([mid - 1e-6, mid + 2e-6], dtype=torch.float32)  # sums behind true 0.2998056, 0.2998047
    v = x.to(torch.bfloat16).float()
    assert v[0] < v[1]
    keep, _ = _kept(v, torch.full((2,), 2e-6), 1, 1)
    assert keep.all()
