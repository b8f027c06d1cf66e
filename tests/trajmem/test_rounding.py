"""Canonical scores are the float32 rounding of the exact inner product, whatever order the
float64 sums took (matrix-vector, matrix-matrix, the compiled kernel, a GPU): checked against
exact rational arithmetic, on scores built to sit on and next to float32 rounding midpoints."""

from __future__ import annotations

import os
import threading
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trajmem.index import canonical_topk, kernels
from trajmem.index.canonical import GROUP_MIN_QUERIES
from trajmem.index.rounding import correctly_rounded, float64_error_bound


def _exact_round(k: np.ndarray, q: np.ndarray) -> np.float32:
    """The float32 nearest to the exact Σ kᵢqᵢ (ties to even), in rational arithmetic."""
    s = sum((Fraction(float(a)) * Fraction(float(b)) for a, b in zip(k, q)), Fraction(0))
    a = np.float32(float(s))
    cands = [np.nextafter(a, np.float32(-np.inf)), a, np.nextafter(a, np.float32(np.inf))]
    dist = [abs(Fraction(float(c)) - s) for c in cands]
    best = min(dist)
    ties = [c for c, x in zip(cands, dist) if x == best]
    return min(ties, key=lambda c: int(np.array(c).view(np.uint32)) & 1)  # even mantissa wins


def _unit_keys_and_queries(rng: np.random.Generator, n: int, b: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` unit float32 keys and ``b`` unit queries (float64 holding float32 values) of ``d`` dims."""
    keys = rng.standard_normal((n, d))
    keys = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    q = rng.standard_normal((b, d))
    return keys, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)


def _within_float64_bound(value: float, key: np.ndarray, query: np.ndarray) -> bool:
    """Whether a float64 sum lies within the float64 error bound of the exact Σ kᵢqᵢ."""
    exact = sum((Fraction(float(a)) * Fraction(float(b)) for a, b in zip(key, query)), Fraction(0))
    bound = float64_error_bound(len(key)) * float(np.abs(key.astype(np.float64) * query).sum())
    return abs(Fraction(float(value)) - exact) <= Fraction(bound)


@given(seed=st.integers(0, 2**31 - 1), d=st.integers(1, 48), push=st.floats(-1.0, 1.0))
def test_any_float64_sum_within_the_bound_rounds_as_the_exact_product(seed, d, push):
    rng = np.random.default_rng(seed)
    keys = rng.standard_normal((20, d))
    keys = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    q = rng.standard_normal(d)
    q = (q / np.linalg.norm(q)).astype(np.float32).astype(np.float64)
    rows = np.arange(20)
    # another summation order: anywhere within the error bound of the float64 sum
    s64 = keys.astype(np.float64) @ q
    s64 = s64 + push * float64_error_bound(d) * np.abs(keys.astype(np.float64) * q).sum(1)
    got = correctly_rounded(keys, rows, q, s64)
    want = np.array([_exact_round(keys[i], q) for i in rows], np.float32)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("offset_ulps", [0, 1, -1, 3, -3])
@pytest.mark.parametrize("wrong_side", [-1.0, 1.0])
def test_scores_on_and_beside_a_rounding_midpoint(offset_ulps, wrong_side):
    """k·q = a + ulp(a)/2 + δ exactly (a float32, δ a few float64 ulps or 0), and the float64
    estimate pushed across the midpoint: the result is the exact rounding (ties to even)."""
    for a in (np.float32(0.75), np.float32(0.7500001), np.float32(0.5), np.float32(0.99999994)):
        half = (float(np.nextafter(a, np.float32(1.0))) - float(a)) / 2
        delta = offset_ulps * 2.0**-60
        # keys: [a, half, delta-ish] against q = [1, 1, 1]; every part exact in float32
        parts = np.array([a, half, delta], np.float32)
        assert float(parts[2]) == delta
        k = np.zeros((1, 8), np.float32)
        k[0, :3] = parts
        q = np.zeros(8)
        q[:3] = 1.0
        exact = float(a) + half + delta  # exact in float64 here
        est = np.array([exact + wrong_side * 2.0**-50])
        got = correctly_rounded(k, np.array([0]), q, est)
        assert got[0] == _exact_round(k[0], q), (a, offset_ulps, wrong_side)


def test_the_compiled_kernel_is_built_where_a_compiler_is():
    import shutil

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler here: trajmem runs on numpy alone")
    if os.environ.get("TRAJMEM_NO_KERNELS"):
        pytest.skip("TRAJMEM_NO_KERNELS switches the kernel off")
    assert kernels.available(), "setup.py should have compiled trajmem/index/_kernels.c"


@pytest.mark.parametrize("each", [False, True])
def test_kernel_sums_within_the_float64_bound_of_the_exact_product(each):
    """gather_dot64 (rows x every query) and gather_dot64_each (each query its own rows): every
    float64 sum within the float64 bound of the exact product; empty, float64 keys (numpy's turn),
    mismatched shapes and rows outside the keys handled."""
    if not kernels.available():
        pytest.skip("the compiled kernel was not built here")
    rng = np.random.default_rng(42)
    for d in (1, 7, 16, 33, 300):
        keys = rng.standard_normal((50, d)).astype(np.float32)
        q = rng.standard_normal((6, d)).astype(np.float32).astype(np.float64)
        if each:
            rows = rng.integers(0, 50, (6, 9 if d % 2 else 17))  # one and two blocks of eight
            got = kernels.gather_dot64_each(keys, rows, q)
            pairs = [(got[j, i], r, j) for j in range(6) for i, r in enumerate(rows[j])]
        else:
            rows = rng.integers(0, 50, 40)
            got = kernels.gather_dot64(keys, rows, q)
            pairs = [(got[i, j], r, j) for i, r in enumerate(rows) for j in range(6)]
        assert got.shape == (rows.shape if each else (40, 6))
        for value, r, j in pairs:
            assert _within_float64_bound(value, keys[r], q[j])
    fn = kernels.gather_dot64_each if each else kernels.gather_dot64
    empty = np.zeros((6, 0) if each else 0, np.int64)
    assert fn(keys, empty, q).shape == ((6, 0) if each else (0, 6))
    assert fn(keys.astype(np.float64), rows, q) is None  # not float32: numpy's turn
    with pytest.raises(ValueError, match="must agree" if each else "queries must have shape"):
        fn(keys, rows, q[:, :-1])
    for bad in (-1, 50):  # never a read outside the keys
        where = np.array([[0, bad]] * 6) if each else np.array([0, bad])
        with pytest.raises(IndexError, match=f"row {bad} is outside the 50 rows"):
            fn(keys, where, q)


def test_compiled_and_numpy_paths_give_identical_batches(monkeypatch):
    """A batch large enough for the grouped pass, lone queries, and long shortlists: the same
    ids and scores with the kernel and with numpy alone."""
    rng = np.random.default_rng(42)
    n, d, k, b = 3000, 256, 20, GROUP_MIN_QUERIES + 5
    keys = rng.standard_normal((n, d))
    keys = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    q = keys[rng.integers(0, n, b)] + 0.05 * rng.standard_normal((b, d)).astype(np.float32)
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)
    ids = rng.permutation(n).astype(np.int64)
    short = [rng.choice(n, 2500 if i % 5 == 0 else 400, replace=False) for i in range(b)]
    runs = []
    for off in (False, True):
        if off:
            monkeypatch.setattr(kernels, "available", lambda: False)
            monkeypatch.setattr(kernels, "gather_dot64", lambda *a, **kw: None)
        runs.append(canonical_topk(keys, short, q, ids, k))
        runs.append(canonical_topk(keys, short[:1], q[:1], ids, k))
    for a, c in zip(runs[:2], runs[2:]):
        np.testing.assert_array_equal(a[0], c[0])
        np.testing.assert_array_equal(a[1], c[1])


def test_a_batch_of_alike_and_unlike_queries_equals_each_query_alone():
    """The grouped pass multiplies a group's shared rows by all its queries and re-scores a group
    whose queries share few rows query by query: both within one batch give what each query
    alone gives, ids and scores."""
    from trajmem.index import canonical

    rng = np.random.default_rng(42)
    n, d, k = 4000, 128, 30
    keys = rng.standard_normal((n, d))
    keys = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    base = rng.standard_normal((4, d))
    alike = np.repeat(base, 4, axis=0) + 1e-3 * rng.standard_normal((16, d))  # 4 groups of near-copies
    unlike = rng.standard_normal((12, d))
    q = np.concatenate([alike, unlike])
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)
    ids = rng.permutation(n).astype(np.int64)
    shared = [np.sort(rng.choice(n, 350, replace=False)) for _ in range(4)]
    short = [shared[i // 4][rng.random(350) < 0.9] for i in range(16)]  # a group shares most rows
    short += [rng.choice(n, 300, replace=False) for _ in range(12)]  # these share almost none
    groups = canonical._groups(q, canonical.GROUP_QUERIES)
    share = [
        len(np.unique(np.concatenate([short[i] for i in g]))) / sum(len(short[i]) for i in g) for g in groups
    ]
    assert min(share) <= canonical.GROUP_MAX_UNION_SHARE < max(share)  # both passes run
    rows, scores = canonical_topk(keys, short, q, ids, k)
    for i in range(len(q)):
        r1, s1 = canonical_topk(keys, short[i : i + 1], q[i : i + 1], ids, k)
        np.testing.assert_array_equal(rows[i], r1[0])
        np.testing.assert_array_equal(scores[i], s1[0])


def test_concurrent_batches_leave_the_blas_threads_as_they_were():
    """The grouped pass holds numpy's BLAS to one thread while it runs; searches from many
    threads at once must hand the user's setting back when the last one leaves."""
    from threadpoolctl import threadpool_info

    before = [(i["filepath"], i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]
    rng = np.random.default_rng(42)
    keys = rng.standard_normal((2000, 64))
    keys = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    q = keys[: GROUP_MIN_QUERIES * 2].astype(np.float64)
    short = [rng.choice(2000, 300, replace=False) for _ in q]
    ids = np.arange(2000)
    ref = canonical_topk(keys, short, q, ids, 10)
    errors = []

    def run():
        for _ in range(5):
            got = canonical_topk(keys, short, q, ids, 10)
            if not (np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])):
                errors.append("differs")

    threads = [threading.Thread(target=run) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    after = [(i["filepath"], i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]
    assert not errors
    assert after == before


@given(seed=st.integers(0, 2**31 - 1), d=st.integers(1, 40), b=st.integers(1, 4), push=st.floats(-1.0, 1.0))
def test_a_batch_rounds_each_score_as_its_exact_product(seed, d, b, push):
    """correctly_rounded_each (each query with its own rows) equals the exact rounding of every
    product, whatever order the float64 sums came in."""
    from trajmem.index.rounding import correctly_rounded_each

    rng = np.random.default_rng(seed)
    keys = rng.standard_normal((15, d))
    keys = (keys / np.linalg.norm(keys, axis=1, keepdims=True)).astype(np.float32)
    q = rng.standard_normal((b, d))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)
    rows = rng.integers(0, 15, (b, 6))
    s64 = np.einsum("jmd,jd->jm", keys[rows].astype(np.float64), q)
    s64 = s64 + push * float64_error_bound(d) * np.einsum(
        "jmd,jd->jm", np.abs(keys[rows].astype(np.float64)), np.abs(q)
    )
    got = correctly_rounded_each(keys, rows, q, s64)
    want = np.array([[_exact_round(keys[r], q[j]) for r in rows[j]] for j in range(b)], np.float32)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("wrong_side", [-1.0, 1.0])
def test_a_batch_on_a_rounding_midpoint_rounds_exactly(wrong_side):
    """A score exactly on a float32 midpoint (ties to even) and one a float64 ulp beside it, in
    one batch with a plain score: each is the exact rounding."""
    from trajmem.index.rounding import correctly_rounded_each

    a = np.float32(0.75)
    half = (float(np.nextafter(a, np.float32(1.0))) - float(a)) / 2
    k = np.zeros((3, 8), np.float32)
    k[0, :2] = [a, half]  # exactly on the midpoint
    k[1, :3] = [a, half, 2.0**-60]  # just above it
    k[2, 0] = 0.5  # nowhere near one
    q = np.zeros((1, 8))
    q[0, :3] = 1.0
    exact = np.array([[float(a) + half, float(a) + half + 2.0**-60, 0.5]])
    got = correctly_rounded_each(k, np.array([[0, 1, 2]]), q, exact + wrong_side * 2.0**-50)
    np.testing.assert_array_equal(got[0], [_exact_round(k[i], q[0]) for i in range(3)])


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("b", [1, 3, GROUP_MIN_QUERIES + 2])
def test_shortlists_as_one_matrix_give_what_the_lists_give(threads, b):
    """A FAISS search hands its shortlists over as one (B, m) matrix, re-scored as a whole batch:
    the same rows and scores as the same shortlists handed over as a list (query by query, in
    groups), in FAISS's order or any other; a matrix in which a query repeats a row goes the
    general way and still agrees."""
    from trajmem.index.base import Shortlists

    rng = np.random.default_rng(42)
    n, d, k, m = 3000, 64, 25, 40
    keys, q = _unit_keys_and_queries(rng, n, b, d)
    ids = rng.permutation(n).astype(np.int64)
    ids[:200] = ids[:200] // 2 * 2 - ids[:200] % 2  # still unique, in another order
    mat = np.stack([rng.choice(n, m, replace=False) for _ in range(b)])
    keys[mat[0, 1]] = keys[mat[0, 0]]  # a tie on the score: the id decides
    want = canonical_topk(keys, [r.copy() for r in mat], q, ids, k, threads=threads)
    got = canonical_topk(keys, Shortlists.from_matrix(mat, np.arange(m) < k), q, ids, k, threads=threads)
    for a, c in zip(want, got):
        np.testing.assert_array_equal(a, c)
    dup = mat.copy()
    dup[:, -1] = dup[:, 0]  # each query repeats one row: its m - 1 distinct rows decide
    want = canonical_topk(keys, [r.copy() for r in dup], q, ids, k, threads=threads)
    got = canonical_topk(keys, Shortlists.from_matrix(dup), q, ids, k, threads=threads)
    for a, c in zip(want, got):
        np.testing.assert_array_equal(a, c)


def test_a_matrix_with_a_row_outside_the_memory_is_refused():
    from trajmem.errors import ConfigError
    from trajmem.index.base import Shortlists

    keys = np.eye(8, dtype=np.float32)
    q = np.eye(8)[:2]
    for bad in (-1, 8):
        mat = np.array([[0, 1, 2], [3, 4, bad]])
        with pytest.raises(ConfigError, match=f"row {bad}, outside the memory's 8 rows"):
            canonical_topk(keys, Shortlists.from_matrix(mat), q, np.arange(8), 2)
    with pytest.raises(ConfigError, match="fewer than k=4"):
        canonical_topk(keys, Shortlists.from_matrix(np.array([[0, 1, 2]])), q[:1], np.arange(8), 4)


def test_a_matrix_over_keys_the_kernel_cannot_read_and_from_a_pool_worker():
    """Keys that are not C-contiguous float32 (the kernel's None) take the general path; a batch
    re-scored from inside one of the pool's own workers stays on that worker (no wait on the
    pool it runs in). Both give what the list path gives."""
    from trajmem.index.base import Shortlists
    from trajmem.index.pool import thread_pool

    rng = np.random.default_rng(42)
    n, d, k, b = 500, 32, 10, 6
    keys, q = _unit_keys_and_queries(rng, n, b, d)
    ids = np.arange(n, dtype=np.int64)
    mat = np.stack([rng.choice(n, 30, replace=False) for _ in range(b)])
    want = canonical_topk(keys, [r.copy() for r in mat], q, ids, k)
    short = Shortlists.from_matrix(mat)
    for got in (
        canonical_topk(np.asfortranarray(keys), short, q, ids, k, threads=2),
        thread_pool().submit(canonical_topk, keys, short, q, ids, k, threads=2).result(),
    ):
        for a, c in zip(want, got):
            np.testing.assert_array_equal(a, c)
