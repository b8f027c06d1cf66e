"""Every bad input gets a TrajmemError that names the problem and the value."""

import numpy as np
import pytest

import trajmem
from trajmem import errors as E
from trajmem.encoders import CoordinateEncoder, FourierEncoder

ENC = FourierEncoder()
TRAJ = trajmem.synth.generate(50, seed=42).future


@pytest.fixture(scope="module")
def mem():
    return trajmem.TrajectoryMemory.build(
        TRAJ, ENC, metadata={"log": np.repeat(["a", "b"], 25)}, progress=False
    )


def q(n=2):
    return trajmem.Query(ENC.encode(TRAJ[:n]), ENC.fingerprint)


def test_all_errors_are_trajmem_errors():
    for name in E.__all__:
        cls = getattr(E, name)
        assert issubclass(cls, E.TrajmemError) or issubclass(cls, UserWarning)


@pytest.mark.parametrize(
    "bad, err, match",
    [
        (np.zeros((5, 8)), E.ShapeError, r"shape \(5, 8\)"),
        (np.zeros((0, 8, 3)), E.EmptyInputError, "empty"),
        (np.full((3, 8, 3), np.nan), E.NonFiniteError, "nan"),
        ([["x"]], E.DtypeError, "dtype"),
    ],
)
def test_build_bad_trajectories(bad, err, match):
    with pytest.raises(err, match=match):
        trajmem.TrajectoryMemory.build(bad, ENC, progress=False)


def test_from_keys_errors():
    t = np.zeros((3, 8, 3), np.float32)
    good = np.ones((3, 16), np.float32)
    with pytest.raises(E.ZeroNormError, match="row 1"):
        bad = good.copy()
        bad[1] = 0
        trajmem.TrajectoryMemory.from_keys(bad, t, fingerprint="f")
    with pytest.raises(E.NonFiniteError, match=r"index \(2, 3\)"):
        bad = good.copy()
        bad[2, 3] = np.inf
        trajmem.TrajectoryMemory.from_keys(bad, t, fingerprint="f")
    with pytest.raises(E.ShapeError, match="4 rows but trajectories have 3"):
        trajmem.TrajectoryMemory.from_keys(np.ones((4, 16)), t, fingerprint="f")
    with pytest.raises(E.MissingFingerprintError, match="fingerprint"):
        trajmem.TrajectoryMemory.from_keys(good, t, fingerprint="")
    with pytest.raises(E.EmptyInputError):
        trajmem.TrajectoryMemory.from_keys(np.ones((0, 16)), np.zeros((0, 8, 3)), fingerprint="f")
    with pytest.raises(E.DuplicateIdError, match=r"\[7\]"):
        trajmem.TrajectoryMemory.from_keys(good, t, fingerprint="f", ids=[7, 7, 1])
    with pytest.raises(E.DtypeError, match="integers"):
        trajmem.TrajectoryMemory.from_keys(good, t, fingerprint="f", ids=[0.5, 1, 2])
    with pytest.raises(E.ShapeError, match=r"\(3,\)"):
        trajmem.TrajectoryMemory.from_keys(good, t, fingerprint="f", ids=[1, 2])
    with pytest.raises(E.ShapeError, match="metadata column 'log'"):
        trajmem.TrajectoryMemory.from_keys(good, t, fingerprint="f", metadata={"log": ["a"]})
    with pytest.raises(E.ConfigError, match="normalization"):
        trajmem.TrajectoryMemory.from_keys(good, t, fingerprint="f", normalization="l2")


@pytest.mark.parametrize("k", [0, -1, 51, 10**9])
def test_k_out_of_range(mem, k):
    with pytest.raises(E.InvalidKError, match=f"k={k} is outside 1..len\\(memory\\) = 1..50"):
        mem.search(q(), k)


@pytest.mark.parametrize("k", [2.5, "3", True, None])
def test_k_not_an_integer(mem, k):
    with pytest.raises(E.InvalidKError, match="k must be an integer"):
        mem.search(q(), k)


def test_k_beyond_what_exclusions_leave(mem):
    with pytest.raises(E.InvalidKError, match="after exclusions query 0 can return only 25"):
        mem.search(q(1), 26, exclude={"log": "a"})
    with pytest.raises(E.InvalidKError, match="only 48"):
        mem.search(q(1), 49, exclude={"ids": [0, 1]})


def test_fingerprint_mismatch(mem):
    other = CoordinateEncoder()
    with pytest.raises(E.FingerprintMismatchError, match="re-encode"):
        mem.search(trajmem.Query(np.ones((1, 8, 32)), other.fingerprint), 3)
    with pytest.raises(E.FingerprintMismatchError):
        mem.search(ENC.encode(TRAJ[:1]), 3, fingerprint="sha256:stale")
    with pytest.raises(E.FingerprintMismatchError, match="contradicts"):
        mem.search(q(), 3, fingerprint="sha256:other")
    with pytest.raises(E.FingerprintMismatchError, match="cannot add"):
        mem.add(TRAJ[:2], FourierEncoder(n_bands=4), progress=False)


def test_bare_array_needs_fingerprint(mem):
    with pytest.raises(E.MissingFingerprintError, match="unchecked=True"):
        mem.search(ENC.encode(TRAJ[:1]), 3)


def test_bad_queries(mem):
    with pytest.raises(E.ZeroNormError, match="query has 1 zero-norm row"):
        mem.search(trajmem.Query(np.zeros((1, 8, 32)), ENC.fingerprint), 3)
    with pytest.raises(E.NonFiniteError, match="nan"):
        mem.search(trajmem.Query(np.full((1, 8, 32), np.nan), ENC.fingerprint), 3)
    with pytest.raises(E.ShapeError, match=r"\(N, 8, 32\)"):
        mem.search(trajmem.Query(np.ones((1, 8, 31)), ENC.fingerprint), 3)
    with pytest.raises(E.EmptyInputError, match="empty"):
        mem.search(trajmem.Query(np.ones((0, 8, 32)), ENC.fingerprint), 3)
    with pytest.raises(E.DtypeError, match="dtype"):
        trajmem.Query(np.array([["a"]]), ENC.fingerprint)
    with pytest.raises(E.ConfigError, match="fingerprint"):
        trajmem.Query(np.ones((1, 8, 32)), "")


def test_bad_exclusions(mem):
    with pytest.raises(E.MetadataError, match="no such metadata column.*'log'"):
        mem.search(q(), 3, exclude={"town": "x"})
    with pytest.raises(E.ShapeError, match=r"one per query \(2,\)"):
        mem.search(q(), 3, exclude={"log": ["a", "b", "a"]})
    with pytest.raises(E.MetadataError, match="cannot match"):
        mem.search(q(), 3, exclude={"log": 3})
    with pytest.raises(E.MetadataError, match="integer memory ids"):
        mem.search(q(), 3, exclude={"ids": ["a"]})


def test_add_errors(mem):
    m = trajmem.TrajectoryMemory.build(TRAJ, ENC, progress=False)
    with pytest.raises(E.DuplicateIdError, match="already in the memory"):
        m.add(TRAJ[:2], ENC, ids=[0, 100], progress=False)
    with pytest.raises(E.MetadataError, match="metadata columns"):
        m.add(TRAJ[:2], ENC, metadata={"log": ["a", "b"]}, progress=False)
    with pytest.raises(E.ShapeError, match="T = 8"):
        m.add(np.zeros((2, 6, 3)), ENC, progress=False)
    with pytest.raises(E.ConfigError, match="dedup"):
        trajmem.TrajectoryMemory.build(TRAJ, ENC, dedup="fuzzy", progress=False)
    with pytest.raises(E.ConfigError, match="batch_size"):
        trajmem.TrajectoryMemory.build(TRAJ, ENC, batch_size=0, progress=False)


@pytest.mark.parametrize("bad_row", [-1, 50])
def test_canonical_rescore_refuses_rows_outside_the_memory(mem, bad_row):
    from trajmem.index import canonical_topk

    keys = mem.keys
    shortlist = np.array([0, 1, 2, bad_row])
    with pytest.raises(E.ConfigError, match=f"row {bad_row}, outside the memory's 50 rows"):
        canonical_topk(keys, [shortlist], keys[:1].astype(np.float64), np.arange(50), 3)


def test_a_missing_optional_dependency_names_its_extra(monkeypatch, tmp_path, capsys):
    """scikit-learn (reduced index, k-means without FAISS), matplotlib (plots) and FAISS are
    extras: without them, a ConfigError names the extra to install, never an ImportError."""
    import sys

    import trajmem.construct
    import trajmem.plots
    from trajmem.errors import ConfigError

    s = trajmem.synth.generate(300, seed=42)
    mem = trajmem.TrajectoryMemory.build(s.future, trajmem.encoders.FourierEncoder(), progress=False)
    for name in ("sklearn", "sklearn.decomposition", "sklearn.cluster", "matplotlib", "faiss"):
        monkeypatch.setitem(sys.modules, name, None)  # import raises ImportError
    with pytest.raises(ConfigError, match=r"trajmem\[reduced\]"):
        mem.add_index("reduced", dim=8, directory=False)
    with pytest.raises(ConfigError, match=r"trajmem\[reduced\]"):
        trajmem.construct.kmeans_vocabulary(s.future, 4, backend="sklearn")
    with pytest.raises(ConfigError, match=r"trajmem\[faiss\]"):
        trajmem.construct.kmeans_vocabulary(s.future, 4, backend="faiss")
    with pytest.raises(ConfigError, match=r"trajmem\[plots\]"):
        trajmem.plots.plot_min_ade_vs_k({"a": ([1, 2], [1.0, 0.5])}, tmp_path / "p.png")
    from trajmem.cli import main

    assert main(["demo", "--n", "100", "--n-queries", "5", "--out", str(tmp_path), "--quiet"]) == 2
    assert "trajmem[plots]" in capsys.readouterr().err
