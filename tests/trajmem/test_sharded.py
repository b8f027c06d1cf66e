"""Sharded memories on a Dask LocalCluster of two worker processes."""

import json
import os
import shutil

import numpy as np
import pytest

pytest.importorskip("distributed", reason="the dask extra is not installed")
zarr = pytest.importorskip("zarr")

import trajmem  # noqa: E402
from trajmem.encoders import CoordinateEncoder, FourierEncoder  # noqa: E402
from trajmem.errors import ConfigError, FingerprintMismatchError, StorageError  # noqa: E402
from trajmem.sharded import ShardedMemory, build_sharded  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
        ) as lc,
        Client(lc) as client,
    ):
        yield client


@pytest.fixture(scope="module")
def source(tmp_path_factory, synth_set):
    path = tmp_path_factory.mktemp("src") / "traj.zarr"
    arr = zarr.create_array(
        str(path), shape=synth_set.future[:1500].shape, chunks=(256, 8, 3), dtype="float32"
    )
    arr[:] = synth_set.future[:1500]
    return str(path), synth_set.future[:1500]


def _queries(synth_set):
    enc = FourierEncoder()
    return trajmem.Query(enc.encode(synth_set.future[1600:1620]), enc.fingerprint)


def test_sharded_build_and_search_equal_one_memory(cluster, source, synth_set, tmp_path):
    src, traj = source
    enc = FourierEncoder()
    report = build_sharded(src, enc, tmp_path / "m", shard_rows=400, client=cluster)
    assert (report.shards, report.built, report.rows) == (4, 4, 1500)
    sharded = ShardedMemory.open(tmp_path / "m", client=cluster)
    single = trajmem.TrajectoryMemory.build(traj, enc, progress=False)
    q = _queries(synth_set)
    a, b = sharded.search(q, 50), single.search(q, 50)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)
    excl = sharded.search(q, 20, exclude={"ids": b.ids[0, :5]})
    ref = single.search(q, 20, exclude={"ids": b.ids[0, :5]})
    np.testing.assert_array_equal(excl.ids, ref.ids)
    local = ShardedMemory.open(tmp_path / "m").search(q, 50)  # no client: the same answer
    np.testing.assert_array_equal(local.ids, b.ids)
    # building again is idempotent: every shard is kept, nothing is duplicated
    again = build_sharded(src, enc, tmp_path / "m", shard_rows=400, client=cluster)
    assert (again.built, again.skipped) == (0, 4)


def test_a_killed_worker_and_an_interrupted_build_resume_to_the_same_memory(
    cluster, source, synth_set, tmp_path
):
    src, traj = source
    enc = FourierEncoder()
    root = tmp_path / "m"
    # an interrupted build: some shards written, no manifest yet
    build_sharded(src, enc, root, shard_rows=300, client=None)
    (root / "manifest.json").unlink()
    shutil.rmtree(root / "shard-00003.zarr")
    shutil.rmtree(root / "shard-00001.zarr")
    with pytest.raises(StorageError, match="did not finish"):
        ShardedMemory.open(root)

    # resume on the cluster: every worker dies (os._exit) at a named stage, the first row
    # write of the shard it saves, and is restarted clean by its nanny; the tasks are retried
    def die_in_first_write():
        from trajmem.storage import zarr_store

        real = zarr_store.write_rows

        def dying(*a, **k):
            os._exit(1)

        zarr_store.write_rows = dying
        zarr_store._real_write_rows = real

    before = set(cluster.scheduler_info()["workers"])
    cluster.run(die_in_first_write)
    report = build_sharded(src, enc, root, shard_rows=300, client=cluster)
    cluster.wait_for_workers(2)
    assert not before & set(cluster.scheduler_info()["workers"])  # both workers really died
    assert report.rows == 1500 and report.skipped == 3 and report.built == 2
    sharded = ShardedMemory.open(root, client=cluster)
    q = _queries(synth_set)
    res = sharded.search(q, len(traj))  # every row exactly once
    assert sorted(res.ids[0].tolist()) == list(range(1500))
    single = trajmem.TrajectoryMemory.build(traj, enc, progress=False).search(q, 40)
    np.testing.assert_array_equal(sharded.search(q, 40).scores, single.scores)


KILLED_BUILD = """
import os, signal, sys
from trajmem.encoders import FourierEncoder
from trajmem.sharded import build_sharded
from trajmem.storage import zarr_store
src, root, at = sys.argv[1], sys.argv[2], int(sys.argv[3])
real, calls = zarr_store.write_rows, [0]
def dying(*a, **k):
    calls[0] += 1
    if calls[0] == at:
        os.kill(os.getpid(), signal.SIGKILL)  # killed inside a shard's first save
    return real(*a, **k)
zarr_store.write_rows = dying
build_sharded(src, FourierEncoder(), root, shard_rows=300)
"""


@pytest.mark.parametrize("at", [1, 4, 9])
def test_a_build_killed_inside_a_shard_resumes_with_every_row_once(source, synth_set, tmp_path, at):
    import subprocess
    import sys
    from pathlib import Path

    src, traj = source
    root = tmp_path / "m"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    out = subprocess.run([sys.executable, "-c", KILLED_BUILD, src, str(root), str(at)], env=env)
    assert out.returncode == -9
    assert not (root / "manifest.json").exists()
    report = build_sharded(src, FourierEncoder(), root, shard_rows=300)
    assert report.rows == 1500 and report.built >= 1
    res = ShardedMemory.open(root).search(_queries(synth_set), len(traj))
    assert sorted(res.ids[0].tolist()) == list(range(1500))


def test_a_stale_shard_of_another_source_is_rebuilt(source, synth_set, tmp_path):
    src, traj = source
    enc = FourierEncoder()
    root = tmp_path / "m"
    build_sharded(src, enc, root, shard_rows=500)
    other = tmp_path / "other.zarr"
    arr = zarr.create_array(str(other), shape=traj.shape, chunks=(256, 8, 3), dtype="float32")
    arr[:] = synth_set.future[1500:3000]  # same row count, same encoder, other trajectories
    report = build_sharded(str(other), enc, root, shard_rows=500)
    assert (report.built, report.skipped) == (3, 0)
    q = _queries(synth_set)
    res = ShardedMemory.open(root).search(q, 30)
    ref = trajmem.TrajectoryMemory.build(synth_set.future[1500:3000], enc, progress=False).search(q, 30)
    np.testing.assert_array_equal(res.ids, ref.ids)
    np.testing.assert_array_equal(res.trajectories, ref.trajectories)


def test_a_manifest_that_lists_a_shard_twice_or_leaves_rows_out_is_refused(source, tmp_path):
    src, _ = source
    root = tmp_path / "m"
    build_sharded(src, FourierEncoder(), root, shard_rows=500)
    good = json.loads((root / "manifest.json").read_text())
    cases = {
        "more than once": lambda m: m["shards"].append(dict(m["shards"][0])),
        "in no shard": lambda m: m["shards"].pop(1),
        "cover rows": lambda m: m.update(n=m["n"] + 10),
        "overlap": lambda m: m["shards"][1].update(start=m["shards"][1]["start"] - 5),
        "no shard": lambda m: m.update(shards=[]),
    }
    for what, change in cases.items():
        m = json.loads(json.dumps(good))
        change(m)
        (root / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(StorageError, match=what):
            ShardedMemory.open(root)


def test_a_rerun_on_the_same_client_runs_afresh(cluster, tmp_path, synth_set):
    from trajmem.errors import NonFiniteError

    enc = FourierEncoder()
    src = tmp_path / "src.zarr"
    arr = zarr.create_array(str(src), shape=(600, 8, 3), chunks=(200, 8, 3), dtype="float32")
    bad = synth_set.future[:600].copy()
    bad[450, 3, 0] = np.nan  # the task of the last shard fails on its worker
    arr[:] = bad
    with pytest.raises(NonFiniteError) as failed:  # excinfo keeps the failed futures alive
        build_sharded(str(src), enc, tmp_path / "m", shard_rows=200, client=cluster)
    arr[:] = synth_set.future[:600]  # the same source, mended
    report = build_sharded(str(src), enc, tmp_path / "m", shard_rows=200, client=cluster)
    assert report.rows == 600 and report.built >= 1 and failed.value is not None
    res = ShardedMemory.open(tmp_path / "m").search(_queries(synth_set), 600)
    assert sorted(res.ids[0].tolist()) == list(range(600))


def test_missing_corrupted_and_foreign_shards_are_named(source, synth_set, tmp_path):
    src, traj = source
    enc = FourierEncoder()
    root = tmp_path / "m"
    build_sharded(src, enc, root, shard_rows=500)
    q = _queries(synth_set)
    # a shard built with another encoder
    other = trajmem.TrajectoryMemory.build(
        traj[500:1000], CoordinateEncoder(), ids=np.arange(500, 1000), progress=False
    )
    shutil.rmtree(root / "shard-00001.zarr")
    other.save(root / "shard-00001.zarr")
    with pytest.raises(FingerprintMismatchError, match="shard-00001"):
        ShardedMemory.open(root).search(q, 5)
    # a missing shard
    shutil.rmtree(root / "shard-00001.zarr")
    with pytest.raises(StorageError, match="shard-00001.zarr.*missing"):
        ShardedMemory.open(root)
    # a corrupted shard
    build_sharded(src, enc, root, shard_rows=500)
    chunks = [
        p
        for p in (root / "shard-00002.zarr").rglob("*")
        if p.is_file() and "keys" in str(p) and p.name not in ("zarr.json",)
    ]
    victim = max(chunks, key=lambda p: p.stat().st_size)
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    victim.write_bytes(bytes(raw))
    with pytest.raises(StorageError, match="shard-00002"):
        ShardedMemory.open(root).search(q, 5)
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["format"] == "trajmem-sharded" and len(manifest["shards"]) == 3


def test_cli_build_and_search_on_dask(tmp_path, synth_set, capsys):
    from trajmem.cli import main

    np.save(tmp_path / "traj.npy", synth_set.future[:900])
    rc = main(
        [
            "build",
            f"file://{tmp_path}/sharded",  # built through fsspec, searched below by its path
            "--data",
            str(tmp_path / "traj.npy"),
            "--split",
            "all",
            "--dask",
            "local:2",
            "--shard-rows",
            "300",
            "--json",
            "--quiet",
        ]
    )
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["shards"] == 3 and info["n"] == 900
    np.save(tmp_path / "q.npy", synth_set.future[1600:1605])
    rc = main(
        [
            "search",
            str(tmp_path / "sharded"),
            "--data",
            str(tmp_path / "q.npy"),
            "--split",
            "all",
            "--k",
            "7",
            "--producer",
            "oracle",
            "--dask",
            "local:2",
            "--worker-memory",
            "1GB",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    single = trajmem.TrajectoryMemory.build(synth_set.future[:900], FourierEncoder(), progress=False)
    ref = single.search(
        trajmem.Query(FourierEncoder().encode(synth_set.future[1600:1605]), FourierEncoder().fingerprint), 7
    )
    np.testing.assert_array_equal(np.array(out["ids"]), ref.ids)


def _url_source(url, traj):
    from trajmem.storage.fsspec_store import options

    arr = zarr.create_array(
        url, shape=traj.shape, chunks=(256, 8, 3), dtype="float32", storage_options=options(url)
    )
    arr[:] = traj
    return url


@pytest.mark.parametrize("scheme", ["file", "memory"])
def test_shards_and_manifest_on_fsspec_urls(cluster, source, synth_set, tmp_path, scheme):
    """file:// on the two worker processes; memory:// (one process's file system) without one."""
    import fsspec

    _, traj = source
    base = f"file://{tmp_path}" if scheme == "file" else f"memory://trajmem-sharded/{tmp_path.name}"
    client = cluster if scheme == "file" else None
    src = _url_source(f"{base}/traj.zarr", traj)
    enc = FourierEncoder()
    root = f"{base}/m"
    report = build_sharded(src, enc, root, shard_rows=400, client=client)
    assert (report.shards, report.built, report.rows) == (4, 4, 1500)
    fs, path = fsspec.core.url_to_fs(root)
    names = sorted(p.rsplit("/", 1)[-1] for p in fs.ls(path, detail=False))
    shards = [f"shard-{i:05d}.zarr" for i in range(4)]
    want = sorted(["manifest.json"] + shards + [f"{n}.source.json" for n in shards])
    assert names == want  # each shard with its provenance; no temporaries left
    q = _queries(synth_set)
    single = trajmem.TrajectoryMemory.build(traj, enc, progress=False).search(q, 50)
    res = ShardedMemory.open(root, client=client).search(q, 50)
    np.testing.assert_array_equal(res.ids, single.ids)
    np.testing.assert_array_equal(res.scores, single.scores)
    # idempotent and resumable: without its manifest there is no memory; a rerun completes it
    fs.rm(f"{path}/manifest.json")
    fs.rm(f"{path}/shard-00002.zarr", recursive=True)
    with pytest.raises(StorageError, match="did not finish"):
        ShardedMemory.open(root)
    again = build_sharded(src, enc, root, shard_rows=400, client=client)
    assert (again.built, again.skipped) == (1, 3)
    np.testing.assert_array_equal(ShardedMemory.open(root, client=client).search(q, 50).ids, single.ids)
    # a missing shard is named
    fs.rm(f"{path}/shard-00001.zarr", recursive=True)
    with pytest.raises(StorageError, match="shard-00001.zarr.*missing"):
        ShardedMemory.open(root)


def test_sharded_exclusions_are_those_of_one_memory(source, synth_set, tmp_path):
    from trajmem.errors import InvalidKError, MetadataError

    src, traj = source
    enc = FourierEncoder()
    build_sharded(src, enc, tmp_path / "m", shard_rows=400)
    sharded = ShardedMemory.open(tmp_path / "m")
    single = trajmem.TrajectoryMemory.build(traj, enc, progress=False)
    q = _queries(synth_set)
    top = single.search(q, 30).ids
    # one id list per query, each removing that query's own best 25 (most from one shard)
    per_query = [row[:25] for row in top]
    for excl in ({"ids": per_query}, {"ids": top[0, :7]}):
        a, b = sharded.search(q, 30, exclude=excl), single.search(q, 30, exclude=excl)
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.scores, b.scores)
    # a shard left with fewer rows than k for some queries still contributes what it has
    whole_shard = [np.arange(0, 400) if i % 2 else np.arange(400, 1390) for i in range(len(top))]
    a = sharded.search(q, 200, exclude={"ids": whole_shard})
    b = single.search(q, 200, exclude={"ids": whole_shard})
    np.testing.assert_array_equal(a.ids, b.ids)
    with pytest.raises(InvalidKError, match="after exclusions query 0 can return only 510"):
        sharded.search(q, 600, exclude={"ids": whole_shard})
    with pytest.raises(MetadataError, match="'log'"):
        sharded.search(q, 5, exclude={"log": "a"})


def test_sharded_search_with_the_reduced_index_on_each_shard(cluster, source, synth_set, tmp_path):
    src, traj = source
    enc = FourierEncoder()
    build_sharded(src, enc, tmp_path / "m", shard_rows=500, client=cluster)
    sharded = ShardedMemory.open(tmp_path / "m", client=cluster)
    q = _queries(synth_set)
    exact = sharded.search(q, 50)
    with pytest.raises(ConfigError, match="not attached to this sharded memory: call add_index"):
        sharded.search(q, 50, index="reduced")
    sharded.add_index("reduced", dim=64, alpha=4.0, directory=True)  # built on the workers
    assert sharded.indexes == ["flat", "reduced"]
    red = sharded.search(q, 50, index="reduced")
    recall = np.mean([len(np.intersect1d(a, b)) / 50 for a, b in zip(red.ids, exact.ids)])
    assert recall >= 0.99
    # canonical scores: wherever the reduced result holds the exact top-K it is the exact result
    same = [np.array_equal(a, b) for a, b in zip(red.ids, exact.ids)]
    np.testing.assert_array_equal(red.scores[same], exact.scores[same])
    assert sorted(p.name for p in (tmp_path / "m").iterdir() if p.name.endswith(".indexes"))  # saved beside


def test_the_manifest_names_the_query_shape_so_opening_reads_no_shard(tmp_path, monkeypatch):
    """Format version 2: latent shape and normalisation in the manifest; a search needs no
    shard header. A version-1 manifest (without them) is still read, from shard 0's header."""
    from trajmem import sharded

    s = trajmem.synth.generate(300, seed=42)
    src = tmp_path / "src.zarr"
    zarr.create_array(src, shape=s.future.shape, dtype="float32", chunks=(100, 8, 3))[:] = s.future
    enc = trajmem.encoders.FourierEncoder()
    build_sharded(src, enc, tmp_path / "m", shard_rows=100)
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert manifest["version"] == 2 and manifest["normalization"] == "flat"
    mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    assert tuple(manifest["latent_shape"]) == mem.latent_shape
    q = trajmem.Query(enc.encode(s.future[:5]), enc.fingerprint)

    def no_header(*a, **k):
        raise AssertionError("opening a version-2 sharded memory read a shard header")

    monkeypatch.setattr(sharded, "inspect", no_header)
    got = ShardedMemory.open(tmp_path / "m").search(q, 7)
    np.testing.assert_array_equal(got.ids, mem.search(q, 7).ids)
    monkeypatch.undo()
    del manifest["latent_shape"], manifest["normalization"]
    manifest["version"] = 1
    (tmp_path / "m" / "manifest.json").write_text(json.dumps(manifest))
    old = ShardedMemory.open(tmp_path / "m").search(q, 7)
    np.testing.assert_array_equal(old.ids, got.ids)
    manifest["version"] = 3
    (tmp_path / "m" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(trajmem.storage.UnsupportedVersionError, match="manifest version 3"):
        ShardedMemory.open(tmp_path / "m")


def test_a_sharded_memory_is_a_memory_like_the_single_one(tmp_path):
    """One contract (trajmem.MemoryLike): the same search signature and the same result, ids,
    scores, trajectories and metadata, with exclusions and ranges; indexes an explicit step
    that writes no file unless asked."""
    import zarr

    s = trajmem.synth.generate(600, seed=42)
    t = np.arange(600, dtype=np.float64) * 0.5
    src = tmp_path / "src.zarr"
    zarr.create_array(str(src), shape=s.future.shape, chunks=(200, 8, 3), dtype="float32")[:] = s.future
    enc = FourierEncoder()
    meta = {"log": s.log, "t": t}
    build_sharded(src, enc, tmp_path / "m", shard_rows=200, metadata=meta)
    sharded = ShardedMemory.open(tmp_path / "m")
    single = trajmem.TrajectoryMemory.build(s.future, enc, metadata=meta, progress=False)
    assert isinstance(sharded, trajmem.MemoryLike) and isinstance(single, trajmem.MemoryLike)
    q = trajmem.OracleProducer(enc).produce(s.future[::60])
    kw = {"exclude": {"log": s.log[::60]}, "where": {"t": (10.0, 250.0)}}
    for mem_kw in ({}, kw):
        a, b = sharded.search(q, 7, **mem_kw), single.search(q, 7, **mem_kw)
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.trajectories, b.trajectories)
        assert set(a.metadata) == set(b.metadata) == {"log", "t"}
        for c in a.metadata:
            np.testing.assert_array_equal(a.metadata[c], b.metadata[c])
    res = sharded.search(q, 7, **kw)
    assert ((res.metadata["t"] >= 10.0) & (res.metadata["t"] <= 250.0)).all()
    sharded.add_index("reduced", dim=16, alpha=4.0)  # no directory: no files
    sharded.search(q, 7, index="reduced")
    assert not [p for p in (tmp_path / "m").iterdir() if p.name.endswith(".indexes")]


def _within_budget(monkeypatch, root, budget, traj, enc):
    """The sharded memory at ``root`` searched in this process with a shard cache of ``budget``
    bytes, and the single memory of the same trajectories."""
    from trajmem import sharded as sh

    monkeypatch.setenv(sh.CACHE_ENV, str(budget))
    monkeypatch.setattr(sh, "_WORKER_CACHE", None)
    return ShardedMemory.open(root), trajmem.TrajectoryMemory.build(traj, enc, progress=False)


def _assert_same(a, b):
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)


def test_a_shard_cache_within_a_memory_budget_gives_the_single_memorys_result(
    source, synth_set, tmp_path, monkeypatch
):
    """Each process keeps loaded shards in a byte-bounded LRU: with room for one shard of four
    the search still equals the single memory's, and what stays loaded never passes the budget."""
    from trajmem import sharded as sh

    src, traj = source
    enc = FourierEncoder()
    build_sharded(src, enc, tmp_path / "m", shard_rows=400)
    one = sh._held_bytes(trajmem.TrajectoryMemory.load(tmp_path / "m" / "shard-00000.zarr"))
    sharded, single = _within_budget(monkeypatch, tmp_path / "m", int(1.5 * one), traj, enc)
    q = _queries(synth_set)
    for _ in range(2):
        _assert_same(sharded.search(q, 30), single.search(q, 30))
        cache = sh._shard_cache()
        assert len(cache) == 1 and sum(sh._held_bytes(m) for m in cache.values()) <= 1.5 * one
    # room is made before a load: the shards held and the one coming never pass the budget
    real_load, seen = sh.TrajectoryMemory.load, []

    def load(path, **kw):
        seen.append(sh._shard_cache().total_weight)
        return real_load(path, **kw)

    monkeypatch.setattr(sh.TrajectoryMemory, "load", staticmethod(load))
    sharded.search(q, 30)
    assert seen and max(seen) + one <= 1.5 * one
    monkeypatch.setenv(sh.CACHE_ENV, "lots")
    with pytest.raises(ConfigError, match="number of bytes"):
        sh.shard_cache_budget()


def test_worker_memory_is_checked(capsys):
    from trajmem.cli.common import dask_client

    for bad in ("lots", "-1GB", "0"):
        with pytest.raises(ConfigError, match="--worker-memory"):
            dask_client("local:1", bad)
    with pytest.raises(ConfigError, match="running cluster has its own"):
        dask_client("tcp://127.0.0.1:1", "1GB")


def _resident_bytes(a: np.ndarray) -> int:
    """The resident bytes of the memory mapping holding ``a`` (``/proc/self/smaps``)."""
    address = int(a.ctypes.data)
    lines = open("/proc/self/smaps").read().splitlines()
    inside = False
    for line in lines:
        head = line.split()[0]
        if "-" in head and not head.endswith(":"):
            lo, hi = (int(x, 16) for x in head.split("-"))
            inside = lo <= address < hi
        elif inside and head == "Rss:":
            return int(line.split()[1]) * 1024
    raise AssertionError("no mapping holds the array")


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs Linux's /proc/self/smaps")
@pytest.mark.parametrize("shard_format", ["h5", "zarr"])
def test_memory_mapped_shards_stay_loaded_without_holding_their_keys_pages(
    source, synth_set, tmp_path, monkeypatch, shard_format
):
    """A shard whose keys are mapped from a file (HDF5 in place, zarr through a spill file)
    costs its worker only what it holds in memory: every shard stays loaded within a budget
    that holds the keys of none, each call drops the pages it read from the process again
    (what a Dask worker's memory limit counts), and the result is the single memory's."""
    from trajmem import sharded as sh
    from trajmem.storage import zarr_store

    src, traj = source
    enc = FourierEncoder()
    build_sharded(src, enc, tmp_path / "m", shard_rows=400, shard_format=shard_format)
    names = sorted(p.name for p in (tmp_path / "m").iterdir() if p.name.startswith("shard-"))
    assert [n for n in names if not n.endswith(".source.json")] == [
        f"shard-0000{i}.{shard_format}" for i in range(4)
    ]
    monkeypatch.setattr(zarr_store, "SPILL_BYTES", 0)  # every zarr shard's keys spill
    monkeypatch.setenv("TRAJMEM_SPILL", str(tmp_path / "spill"))
    one = trajmem.TrajectoryMemory.load(tmp_path / "m" / names[0])
    keys_bytes = one.keys.nbytes
    assert sh._held_bytes(one) < keys_bytes / 5  # the keys do not count, the rest does
    assert sh._held_bytes(one) == sh._incoming_bytes(str(tmp_path / "m" / names[0]), None)
    budget = int(4.5 * sh._held_bytes(one))  # no room for one shard's keys
    sharded, single = _within_budget(monkeypatch, tmp_path / "m", budget, traj, enc)
    q = _queries(synth_set)
    for _ in range(2):
        _assert_same(sharded.search(q, 30), single.search(q, 30))
        cache = sh._shard_cache()
        assert len(cache) == 4  # every shard stays loaded: nothing is read again
        for mem in cache.values():
            assert isinstance(mem.keys, np.memmap)
            assert _resident_bytes(mem.keys) == 0  # the scan's pages left the process


def test_hdf5_shards_need_a_local_root_and_a_known_format(source, tmp_path):
    src, _ = source
    with pytest.raises(ConfigError, match="needs a local root"):
        build_sharded(src, FourierEncoder(), f"file://{tmp_path}/m", shard_rows=500, shard_format="h5")
    with pytest.raises(ConfigError, match="shard_format must be one of"):
        build_sharded(src, FourierEncoder(), tmp_path / "m", shard_rows=500, shard_format="parquet")


def test_cli_builds_hdf5_shards(tmp_path, synth_set, capsys):
    from trajmem.cli import main

    np.save(tmp_path / "traj.npy", synth_set.future[:600])
    args = ["build", str(tmp_path / "sharded"), "--data", str(tmp_path / "traj.npy"), "--split", "all"]
    args += ["--dask", "local:1", "--shard-rows", "300", "--shard-format", "h5", "--json", "--quiet"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["shards"] == 2
    assert sorted(p.name for p in (tmp_path / "sharded").glob("shard-*.h5")) == [
        "shard-00000.h5",
        "shard-00001.h5",
    ]
    q = trajmem.Query(FourierEncoder().encode(synth_set.future[700:703]), FourierEncoder().fingerprint)
    got = ShardedMemory.open(tmp_path / "sharded").search(q, 5)
    ref = trajmem.TrajectoryMemory.build(synth_set.future[:600], FourierEncoder(), progress=False).search(
        q, 5
    )
    np.testing.assert_array_equal(got.ids, ref.ids)
    np.testing.assert_array_equal(got.scores, ref.scores)
