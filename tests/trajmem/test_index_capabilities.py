"""Every built-in index declares what it promises (trajmem.index.Capabilities), and the
promises hold: an index that says it is exact answers as the flat index does, one that says it
persists has a file form, an index that declares nothing is taken as approximate."""

from __future__ import annotations

import numpy as np
import pytest

import trajmem
from trajmem.errors import ConfigError
from trajmem.index import Capabilities, capabilities
from trajmem.index.cpu import features
from trajmem.index.registry import persists


def _memory() -> trajmem.TrajectoryMemory:
    rng = np.random.default_rng(42)
    keys = rng.normal(size=(600, 48)).astype(np.float32)
    return trajmem.TrajectoryMemory.from_keys(keys, np.zeros((600, 8, 3), np.float32), fingerprint="sha256:t")


SPECS = [
    ("flat", {}),
    ("reduced", {"dim": 16}),
    ("faiss:Flat", {}),
    ("faiss:IVF8,Flat", {}),
    ("torch", {}),
    ("torch:bfloat16", {}),
    ("torch:bfloat16-pca", {"dim": 16}),
    ("torch:reduced", {"dim": 16}),
]


@pytest.mark.parametrize(("spec", "params"), SPECS, ids=[s for s, _ in SPECS])
def test_each_index_keeps_what_it_declares(spec, params, tmp_path, recwarn):
    if spec.startswith("faiss"):
        pytest.importorskip("faiss", reason="FAISS indexes need the faiss extra")
    if spec.startswith("torch"):
        pytest.importorskip("torch", reason="torch indexes need the torch extra")
    mem = _memory()
    if spec != "flat":
        mem.add_index(spec, **params)
    caps = capabilities(mem.index(spec))
    assert isinstance(caps, Capabilities)
    assert caps.persists == (spec != "flat" and persists(spec))  # the spec table says the same
    if caps.persists:
        mem.save(tmp_path / "m.h5")
        assert mem.save_index(spec).is_dir()
    elif spec != "flat":
        with pytest.raises(ConfigError, match="no file form"):
            mem.save_index(spec)
    if caps.exact:  # the promise: the flat index's answer, ids and scores
        q = np.random.default_rng(7).normal(size=(20, 48)).astype(np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        a = mem.search(q, 25, fingerprint="sha256:t")
        b = mem.search(q, 25, index=spec, fingerprint="sha256:t")
        assert np.array_equal(a.ids, b.ids) and np.array_equal(a.scores, b.scores)
    # precision="auto": bf16 where this CPU has bf16 instructions, float32 (native) elsewhere
    # (a forced bf16 scan on an emulating CPU: test_cpu_paths)
    bf16_here = features()["bf16"] != "emulated"
    assert caps.precision == ("bfloat16" if "bfloat16" in spec and bf16_here else "float32")
    assert caps.native
    assert caps.device == "cpu"


def test_which_indexes_are_exact_and_which_persist():
    pytest.importorskip("torch")
    pytest.importorskip("faiss")
    mem = _memory()
    for spec, params in SPECS[1:]:
        mem.add_index(spec, **params)
    exact = {s for s, _ in SPECS if capabilities(mem.index(s)).exact}
    assert exact == {"flat", "torch", "torch:bfloat16", "torch:bfloat16-pca"}
    assert {s for s, _ in SPECS if capabilities(mem.index(s)).persists} == {
        "reduced",
        "faiss:Flat",
        "faiss:IVF8,Flat",
    }


def test_an_index_that_declares_nothing_is_taken_as_approximate_and_a_wrong_declaration_is_named():
    class Mine:
        name, params_type = "mine", None

        def shortlists(self, queries32, k, *, row_filter=None, params=None):
            return [np.arange(k)] * len(queries32)

    assert capabilities(Mine()) == Capabilities(exact=False, persists=False)
    bad = Mine()
    bad.capabilities = {"exact": True}
    with pytest.raises(ConfigError, match="must be a Capabilities"):
        capabilities(bad)


def test_inverted_lists_of_full_vectors_default_to_a_shortlist_of_k():
    """``IVF…,Flat`` scores the probed lists exactly: a longer shortlist from the same lists
    adds no recall, so its default α is 1; everything else keeps 2."""
    pytest.importorskip("faiss", reason="FAISS indexes need the faiss extra")
    from trajmem.index.faiss_index import default_alpha

    assert default_alpha("IVF64,Flat") == 1.0 and default_alpha("IVF4096_HNSW32,Flat") == 1.0
    for other in ("Flat", "HNSW32", "IVF64,SQ8", "IVF64,PQ8", "PCA16,IVF8,Flat", "OPQ8,IVF8,PQ8"):
        assert default_alpha(other) == 2.0, other
    rng = np.random.default_rng(42)
    keys = rng.normal(size=(4000, 32)).astype(np.float32)
    mem = trajmem.TrajectoryMemory.from_keys(keys, np.zeros((4000, 8, 3), np.float32), fingerprint="sha256:t")
    idx = mem.add_index("faiss:IVF32,Flat", name="ivf")
    assert idx.alpha == 1.0
    q = keys[rng.choice(4000, 50, replace=False)] + 0.3 * rng.normal(size=(50, 32)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    exact = mem.search(q, 40, fingerprint="sha256:t").ids
    got = {}
    for alpha in (1.0, 2.0):
        res = mem.search(q, 40, fingerprint="sha256:t", index="ivf",
                         params=trajmem.IVFParams(nprobe=4, alpha=alpha))  # fmt: skip
        got[alpha] = np.mean([len(np.intersect1d(a, b)) / 40 for a, b in zip(res.ids, exact)])
    assert got[1.0] == got[2.0] < 1.0  # the same recall: the lists probed decide it
