"""Approximate indexes on real-data keys: the reduced (PCA) index and FAISS backends."""

from pathlib import Path

import numpy as np
import pytest

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConfigError, InvalidKError
from trajmem.index import FlatParams, canonical_topk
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
    # the index marks its K best by projection as likely: a hint that never changes a result
    assert all(len(h) == len(r) and h.sum() >= 300 for r, h in zip(short, short.likely))
    plain = canonical_topk(mem.keys, list(short), mem.query_keys(q).astype(np.float64), mem.ids, 300)
    np.testing.assert_array_equal(plain[0], res.rows)
    np.testing.assert_array_equal(plain[1], res.scores)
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


def test_faiss_batch_rescore_and_the_index_own_nprobe(real):
    """A FAISS search re-scores its (B, m) shortlists as one batch: the same rows and scores as
    the same shortlists re-scored query by query. Per-call parameters are built once per
    nprobe, but a search without them still follows the index's own nprobe when its owner
    changes it between calls."""
    pytest.importorskip("faiss", reason="faiss-cpu is not installed")
    from trajmem.index import IVFParams

    mem, q, _ = real
    idx = mem.add_index("faiss:IVF64,Flat", directory=False)
    qk = mem.query_keys(q)
    short = idx.shortlists(qk, 40, params=IVFParams(nprobe=4))
    assert short.matrix is not None and short.matrix.shape == (len(qk), 40)
    whole = canonical_topk(mem.keys, short, qk.astype(np.float64), mem.ids, 30)
    alone = canonical_topk(mem.keys, [r.copy() for r in short], qk.astype(np.float64), mem.ids, 30)
    for a, b in zip(whole, alone):
        np.testing.assert_array_equal(a, b)
    for nprobe in (1, 32, 2):
        idx.index.nprobe = nprobe
        mine = mem.search(q, 20, index="faiss:IVF64,Flat")
        given = mem.search(q, 20, index="faiss:IVF64,Flat", params=IVFParams(nprobe=nprobe))
        np.testing.assert_array_equal(mine.ids, given.ids)
    assert not np.array_equal(
        mem.search(q, 20, index="faiss:IVF64,Flat", params=IVFParams(nprobe=1)).ids,
        mem.search(q, 20, index="faiss:IVF64,Flat", params=IVFParams(nprobe=32)).ids,
    )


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


def test_reduced_index_chooses_dim_and_alpha_from_a_target_recall(real):
    mem, q, exact = real
    idx = mem.add_index("reduced", name="tuned", target_recall=0.999, k=300)
    assert {t["dim"] for t in idx.tuning} >= {16, 64}
    chosen = [t for t in idx.tuning if t["dim"] == idx.z.shape[1]][0]
    assert chosen["recall"] >= 0.999 and idx.alpha >= chosen["alpha"]
    res = mem.search(q, 300, index="tuned")
    assert recall_at_k(res.ids, exact.ids) >= 0.999
    with pytest.raises(ConfigError, match="no projection"):
        mem.add_index("reduced", name="impossible", dim=2, target_recall=1.0, max_alpha=1.0)


def test_recall_at_k_is_the_share_of_exact_ids_found():
    exact = np.array([[1, 2, 3, 4], [5, 6, 7, 8]])
    approx = np.array([[4, 3, 2, 1], [5, 6, 9, 10]])
    assert trajmem.index.recall_at_k(approx, exact) == 0.75
    with pytest.raises(ConfigError, match="one shape"):
        trajmem.index.recall_at_k(approx[:, :3], exact)


def _mem_on_disk(tmp_path, synth_set, n=600):
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:n], FourierEncoder(), progress=False)
    path = tmp_path / "m.h5"
    mem.save(path)
    return trajmem.TrajectoryMemory.load(path), path


def test_index_files_live_beside_the_memory_and_are_reused(tmp_path, synth_set, monkeypatch):
    pytest.importorskip("faiss")
    mem, path = _mem_on_disk(tmp_path, synth_set)
    q = trajmem.Query(FourierEncoder().encode(synth_set.future[700:710]), mem.fingerprint)
    folder = tmp_path / "m.h5.indexes"
    a = mem.add_index("faiss:IVF16,Flat")
    mem.add_index("reduced", dim=16, alpha=4.0)
    assert not folder.exists()  # files only when asked
    assert mem.save_index("faiss:IVF16,Flat") == folder
    mem.add_index("reduced", dim=16, alpha=4.0, directory=True)
    # (hidden .<name>.lock files are the sidecars' writer locks)
    assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == [
        "faiss_IVF16_Flat.faiss",
        "faiss_IVF16_Flat.json",
        "reduced.json",
        "reduced.npz",
    ]
    again = trajmem.TrajectoryMemory.load(path)

    def no_build(*a, **k):
        raise AssertionError("a fresh index file must be loaded, not rebuilt")

    monkeypatch.setattr(trajmem.index.registry, "build_index", no_build)
    b = again.add_index("faiss:IVF16,Flat")
    red = again.add_index("reduced", dim=16, alpha=4.0)
    assert b.index.ntotal == a.index.ntotal and red.z.shape == (600, 16)
    r1 = mem.search(q, 20, index="faiss:IVF16,Flat", params={"nprobe": 4})
    r2 = again.search(q, 20, index="faiss:IVF16,Flat", params={"nprobe": 4})
    np.testing.assert_array_equal(r1.ids, r2.ids)
    with pytest.raises(AssertionError, match="rebuilt"):  # other parameters: not the saved index
        again.add_index("reduced", dim=8, alpha=4.0)


def test_stale_or_damaged_index_files_are_rebuilt(tmp_path, synth_set):
    pytest.importorskip("faiss")
    mem, path = _mem_on_disk(tmp_path, synth_set)
    mem.add_index("faiss:IVF16,Flat", directory=True)
    side = tmp_path / "m.h5.indexes" / "faiss_IVF16_Flat.json"
    import json

    old = json.loads(side.read_text())["keys_digest"]
    mem.add(synth_set.future[600:650], FourierEncoder(), progress=False)
    mem.save(path)
    grown = trajmem.TrajectoryMemory.load(path)
    idx = grown.add_index("faiss:IVF16,Flat", directory=True)  # the keys changed: the saved one is stale
    assert idx.index.ntotal == 650 and json.loads(side.read_text())["keys_digest"] != old
    data = tmp_path / "m.h5.indexes" / "faiss_IVF16_Flat.faiss"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match="damaged"):
        idx = trajmem.TrajectoryMemory.load(path).add_index("faiss:IVF16,Flat")
    assert idx.index.ntotal == 650


def test_cli_bench_reports_every_index(tmp_path, synth_set, capsys):
    import json

    from trajmem.cli import main

    _, path = _mem_on_disk(tmp_path, synth_set, n=800)
    rc = main(
        [
            "bench",
            str(path),
            "--index",
            "flat",
            "--index",
            "reduced",
            "--k",
            "20",
            "--n-queries",
            "8",
            "--batch",
            "1",
            "--batch",
            "4",
            "--repeat",
            "1",
            "--json",
        ]
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    out = report["indexes"]
    assert report["index_files"] is None and not Path(str(path) + ".indexes").exists()  # not asked
    assert [r["index"] for r in out] == ["flat", "reduced"]
    assert out[0]["recall"] == 1.0 and out[0]["identical"] == 1.0
    assert set(out[1]["latency_ms"]) == {"1", "4"} and out[1]["index_bytes"] < out[0]["index_bytes"]


def test_every_index_takes_its_own_typed_search_parameters():
    """Per-call parameters are one typed object (or a mapping of its fields) of the kind the
    index takes; another kind, an unknown field or a bad value is refused by name. A larger
    alpha never lowers recall, and the result never depends on a mapping versus an object."""
    from trajmem.index import HNSWParams, IVFParams, SearchParams

    s = trajmem.synth.generate(3000, seed=42)
    enc = FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    q = trajmem.ConstantVelocityProducer(enc).produce(trajmem.synth.generate(40, seed=7))
    exact = mem.search(q, 30)
    kinds = {
        "reduced": (SearchParams, {"dim": 16, "alpha": 1.0, "directory": False}),
        "faiss:IVF16,Flat": (IVFParams, {"directory": False}),
        "faiss:HNSW16": (HNSWParams, {"directory": False}),
    }
    for spec, (kind, build) in kinds.items():
        mem.add_index(spec, **build)
        assert mem.index(spec).params_type is kind
        low = mem.search(q, 30, index=spec, params=kind(alpha=1.0))
        high = mem.search(q, 30, index=spec, params=kind(alpha=4.0))
        as_map = mem.search(q, 30, index=spec, params={"alpha": 4.0})
        np.testing.assert_array_equal(high.ids, as_map.ids)
        assert recall_at_k(high.ids, exact.ids) >= recall_at_k(low.ids, exact.ids)
        with pytest.raises(ConfigError, match="no search parameter"):
            mem.search(q, 30, index=spec, params={"bogus": 1})
    with pytest.raises(ConfigError, match="takes HNSWParams, got IVFParams"):
        mem.search(q, 30, index="faiss:HNSW16", params=IVFParams(nprobe=2))
    with pytest.raises(ConfigError, match="takes FlatParams, got SearchParams"):
        mem.search(q, 30, params=SearchParams(alpha=2.0))  # the exact index: no shortlist to widen
    np.testing.assert_array_equal(  # chunk_rows per call, as the flat index's parameter
        mem.search(q, 30, params=FlatParams(chunk_rows=7)).ids, mem.search(q, 30, chunk_rows=7).ids
    )
    with pytest.raises(ConfigError, match="takes no alpha"):
        FlatParams(alpha=2.0)
    with pytest.raises(ConfigError, match="chunk_rows is a parameter of the exact"):
        mem.search(q, 30, index="faiss:HNSW16", chunk_rows=7)
    for bad in (0.5, True, "2"):
        with pytest.raises(ConfigError, match="alpha must be"):
            SearchParams(alpha=bad)
    with pytest.raises(ConfigError, match="nprobe must be"):
        IVFParams(nprobe=0)
    with pytest.raises(ConfigError, match="ef_search must be"):
        HNSWParams(ef_search=2.5)
    with pytest.raises(TypeError):
        SearchParams(2.0)  # keyword-only
