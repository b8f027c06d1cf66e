"""Approximate indexes on real-data keys: the reduced (PCA) index and FAISS backends."""

import numpy as np
import pytest

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConfigError, InvalidKError
from trajmem.index.reduced import recall_at_k


@pytest.fixture(scope="module")
def real(windows):
    tr, te = trajmem.data.split_by_log(windows.log_keys, groups=windows.source)
    enc = FourierEncoder()
    rng = np.random.default_rng(42)
    ids = rng.permutation(len(tr)) * 3 + 1000  # memory ids that are not row numbers
    mem = trajmem.TrajectoryMemory.build(windows.future[tr], enc, ids=ids, progress=False)
    q = trajmem.Query(enc.encode(windows.future[te]), enc.fingerprint)
    return mem, q, mem.search(q, 300)


def test_reduced_index_recall_and_exactness(real):
    mem, q, exact = real
    idx = mem.add_index("reduced", dim=64, alpha=4.0)
    res = mem.search(q, 300, index="reduced")
    assert recall_at_k(res.ids, exact.ids) >= 0.999
    assert idx.nbytes < mem.keys.nbytes / 3
    short = idx.shortlists(mem.query_keys(q), 300)
    for b in range(len(res)):
        if set(exact.rows[b]) <= set(short[b].tolist()):  # the true top-K is in the shortlist
            np.testing.assert_array_equal(res.ids[b], exact.ids[b])
            np.testing.assert_array_equal(res.scores[b], exact.scores[b])


@pytest.mark.parametrize("factory", ["HNSW32", "IVF64,Flat", "SQ8", "PCA64,Flat"])
def test_faiss_indexes_keep_memory_ids_and_canonical_scores(real, factory):
    pytest.importorskip("faiss", reason="faiss-cpu is not installed")
    mem, q, exact = real
    mem.add_index(f"faiss:{factory}")
    params = {"nprobe": 16} if factory.startswith("IVF") else None
    res = mem.search(q, 50, index=f"faiss:{factory}", params=params)
    assert np.isin(res.ids, mem.ids).all() and (res.ids >= 1000).all()
    # scores are canonical: the float64 re-score of the stored keys
    qk = mem.query_keys(q).astype(np.float64)
    expect = np.einsum("bkd,bd->bk", mem.keys[res.rows].astype(np.float64), qk).astype(np.float32)
    np.testing.assert_array_equal(res.scores, expect)
    assert recall_at_k(res.ids, exact.ids[:, :50]) > 0.8


def test_k_beyond_what_an_index_answers_raises(real):
    pytest.importorskip("faiss")
    mem, q, _ = real
    mem.add_index("faiss:IVF256,Flat")
    with pytest.raises(InvalidKError, match="raise nprobe"):
        mem.search(q, 300, index="faiss:IVF256,Flat", params={"nprobe": 1})


def test_index_errors(real, synth_set):
    mem, q, _ = real
    with pytest.raises(ConfigError, match="no index"):
        mem.search(q, 5, index="reduced-typo")
    with pytest.raises(ConfigError, match="unknown index"):
        mem.add_index("annoy")
    with pytest.raises(ConfigError, match="FAISS cannot build"):
        mem.add_index("faiss:NotAnIndex")
    with pytest.raises(ConfigError, match="dim"):
        mem.add_index("reduced", dim=0)
    small = trajmem.TrajectoryMemory.build(synth_set.future[:500], FourierEncoder(), progress=False)
    small.add_index("reduced", dim=16)
    small.add(synth_set.future[500:510], FourierEncoder(), progress=False)
    with pytest.raises(ConfigError, match="stale"):
        small.search(
            trajmem.Query(FourierEncoder().encode(synth_set.future[:2]), small.fingerprint),
            5,
            index="reduced",
        )
