"""Every search entry point applies the same checks (one shared function): trajmem.knn,
ShardedMemory.search and TrajectoryMemory.search accept and refuse the same inputs, with the
same named errors; and the bad inputs of the issue's list get named errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import trajmem
from trajmem.errors import (
    ConfigError,
    DtypeError,
    EmptyInputError,
    InvalidKError,
    NonFiniteError,
    ShapeError,
    TrajmemError,
)

ENC = trajmem.encoders.FourierEncoder(n_bands=4)
T, D = ENC.encode(trajmem.synth.generate(1, seed=0).future).shape[1:]
N = 60

_CACHE: dict = {}


def _parts(tmp_path_factory=None):
    if not _CACHE:
        pytest.importorskip("zarr")
        import tempfile

        import zarr

        from trajmem.sharded import ShardedMemory, build_sharded

        s = trajmem.synth.generate(N, seed=42)
        mem = trajmem.TrajectoryMemory.build(s.future, ENC, progress=False)
        d = tempfile.mkdtemp(prefix="trajmem-entry-")
        src = zarr.create_array(f"{d}/src.zarr", shape=s.future.shape, chunks=(20, 8, 3), dtype="float32")
        src[:] = s.future
        build_sharded(f"{d}/src.zarr", ENC, f"{d}/m", shard_rows=25)
        _CACHE.update(mem=mem, sharded=ShardedMemory.open(f"{d}/m"), keys=mem.keys)
    return _CACHE


def outcome(fn):
    try:
        fn()
    except TrajmemError as exc:
        return type(exc).__name__
    except Exception as exc:  # noqa: BLE001 - a raw builtin error is itself the failure
        return f"RAW {type(exc).__name__}: {exc}"
    return "ok"


unit = st.integers(0, 2**32 - 1).map(lambda s: np.random.default_rng(s).normal(size=(3, T * D)) + 0.1)


@st.composite
def queries(draw):
    """Query arrays of every family: good ones, other dtypes, shapes, sizes, NaN/inf, huge."""
    base = draw(unit)
    kind = draw(st.sampled_from(["good", "f32", "latents", "one", "nan", "inf", "huge", "int", "bool",
                                 "complex", "str", "empty", "dim", "ndim", "list"]))  # fmt: skip
    return kind, {
        "good": lambda: base,
        "f32": lambda: base.astype(np.float32),
        "latents": lambda: base.reshape(3, T, D),
        "one": lambda: base[0],
        "nan": lambda: np.where(np.arange(base.size).reshape(base.shape) == 7, np.nan, base),
        "inf": lambda: np.where(np.arange(base.size).reshape(base.shape) == 3, -np.inf, base),
        "huge": lambda: base * 1e39,
        "int": lambda: np.round(base * 10).astype(np.int64) + 1,
        "bool": lambda: base > 0,
        "complex": lambda: base + 1j,
        "str": lambda: np.full(base.shape, "x"),
        "empty": lambda: base[:0],
        "dim": lambda: base[:, :-1],
        "ndim": lambda: base[None],
        "list": lambda: [[1.0, 2.0], [3.0]],
    }[kind]()


ks = st.one_of(st.sampled_from([0, -1, 1, 5, N, N + 1, True, 2.0, "3", None]), st.integers(-3, N + 3))


@given(queries(), ks)
def test_knn_sharded_and_memory_accept_and_refuse_the_same_inputs(q, k):
    parts = _parts()
    _, arr = q
    a = outcome(lambda: trajmem.knn(arr, parts["keys"], k))
    b = outcome(lambda: parts["mem"].search(arr, k, fingerprint=ENC.fingerprint))
    c = outcome(lambda: parts["sharded"].search(arr, k, fingerprint=ENC.fingerprint))
    assert not a.startswith("RAW") and not b.startswith("RAW") and not c.startswith("RAW"), (a, b, c)
    assert b == c, (q[0], k, b, c)
    # knn takes keys (B, d) as they are (float32 inner products, no normalisation), the memories
    # take latents (B, T, D) or (B, T·D) and normalise them in float64
    if q[0] == "huge":
        assert a in ("NonFiniteError", "InvalidKError") and b != "NonFiniteError", (k, a, b)
    elif q[0] != "latents":
        assert a == b, (q[0], k, a, b)


def test_the_three_agree_on_results():
    parts = _parts()
    q = np.random.default_rng(1).normal(size=(4, T * D))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)  # unit float32 keys
    res = trajmem.knn(q, parts["keys"], 10)
    ids, scores = res.ids, res.scores
    r = parts["mem"].search(q, 10, fingerprint=ENC.fingerprint)
    rs = parts["sharded"].search(q, 10, fingerprint=ENC.fingerprint)
    np.testing.assert_array_equal(ids, r.ids)
    np.testing.assert_array_equal(scores, r.scores)
    np.testing.assert_array_equal(rs.ids, r.ids)


def test_knn_names_its_bad_inputs():
    keys = _parts()["keys"]
    bad_keys = keys.copy()
    bad_keys[3, 0] = np.nan
    q = keys[:2]
    with pytest.raises(NonFiniteError, match="keys"):
        trajmem.knn(q, bad_keys, 3)  # a NaN row is never silently dropped
    with pytest.raises(ShapeError, match=r"\(60,\)"):
        trajmem.knn(q, keys, 3, ids=np.arange(5))
    with pytest.raises(InvalidKError, match="outside"):
        trajmem.knn(q, keys, 0)
    with pytest.raises(InvalidKError, match="outside"):
        trajmem.knn(q, keys, len(keys) + 1)
    with pytest.raises(ShapeError, match="dimension"):
        trajmem.knn(q[:, :-2], keys, 3)
    with pytest.raises(EmptyInputError):
        trajmem.knn(q[:0], keys, 1)
    with pytest.raises(ShapeError):
        trajmem.knn(q, keys[:0], 1)


def test_values_that_would_wrap_or_pass_as_metres_are_refused():
    s = trajmem.synth.generate(5, seed=1)
    with pytest.raises(DtypeError, match="int64"):
        trajmem.TrajectoryMemory.build(s.future, ENC, ids=np.array([0, 1, 2, 3, 1e19]), progress=False)
    with pytest.raises(DtypeError, match="booleans"):
        trajmem.TrajectoryMemory.build(s.future > 0, ENC, progress=False)
    # keys are normalised in float64 before the float32 cast: any finite, non-zero row is a key
    keys = ENC.encode(s.future).reshape(5, -1).astype(np.float64) * 1e39
    huge = trajmem.TrajectoryMemory.from_keys(keys, s.future, fingerprint=ENC.fingerprint)
    assert np.isfinite(huge.keys).all() and np.allclose(np.linalg.norm(huge.keys, axis=1), 1, atol=1e-6)
    with pytest.raises(NonFiniteError, match="beyond float32"):  # a float32 array stays float32
        trajmem.TrajectoryMemory.build(s.future * np.float64(1e39), ENC, progress=False)
    with pytest.raises(ConfigError, match="invalid configuration"):
        trajmem.encoders.from_config({"class": "trajmem.encoders.FourierEncoder", "bogus": 1})


def test_the_named_errors_of_the_attack_list():
    from trajmem.errors import DtypeError, MetadataError

    s = trajmem.synth.generate(50, seed=1)
    mem = trajmem.TrajectoryMemory.build(
        s.future, ENC, metadata={"log": s.log, "t": np.arange(50.0)}, progress=False
    )
    q = trajmem.Query(ENC.encode(s.future[:2]), ENC.fingerprint)
    top = trajmem.TrajectoryMemory.build(s.future[:3], ENC, ids=np.array([1, 2, 2**63 - 1]), progress=False)
    with pytest.raises(DtypeError, match="would not fit in int64"):
        top.add(s.future[:2], ENC, progress=False)
    with pytest.raises(MetadataError, match="one value per row"):
        trajmem.TrajectoryMemory.build(s.future[:2], ENC, metadata={"x": [[1], [1, 2]]}, progress=False)
    with pytest.raises(MetadataError, match="not strings, e.g. None"):
        trajmem.TrajectoryMemory.build(
            s.future[:2], ENC, metadata={"x": np.array([None, "a"])}, progress=False
        )
    with pytest.raises(MetadataError, match=r"exclude\['t'\]"):
        mem.search(q, 3, exclude={"t": None})
    with pytest.raises(ConfigError, match="no search parameter"):
        mem.search(q, 3, params={"bogus": 1})
    res = mem.search(q, 5)
    with pytest.raises(ConfigError, match="ks must be positive"):
        trajmem.stats.candidate_stats(res, s.future[:2], ks=(0,))
    with pytest.raises(ConfigError, match="diversity_k"):
        trajmem.stats.candidate_stats(res, s.future[:2], diversity_k=0)
    tiny = ENC.encode(s.future).reshape(50, -1).astype(np.float64) * 1e-300
    made = trajmem.TrajectoryMemory.from_keys(tiny, s.future, fingerprint=ENC.fingerprint)  # as add_keys
    np.testing.assert_allclose(made.keys, mem.keys, atol=1e-6)
