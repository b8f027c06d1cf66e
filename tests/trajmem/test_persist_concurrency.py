"""Nothing the user saved is lost: two writers in real processes (appenders, savers), a stale
writer, a first zarr save killed at every named stage and then redone, foreign data, symbolic
links, damaged memories, missing directories, a held writer lock. Processes meet at barriers
and die at named stages (no timers decide what a test sees)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConcurrentWriteError, ConfigError, StorageError
from trajmem.storage import CorruptedFileError, ForeignFileError

ENC = FourierEncoder(n_bands=4)
REPO = Path(__file__).resolve().parents[2]
CONTAINERS = ["h5", "zarr"]


def memory(n: int, seed: int) -> trajmem.TrajectoryMemory:
    s = trajmem.synth.generate(n, seed=seed)
    return trajmem.TrajectoryMemory.build(s.future, ENC, metadata={"log": s.log}, progress=False)


def _append_worker(path: str, seed: int, barrier, out) -> None:
    mem = trajmem.TrajectoryMemory.load(path)
    s = trajmem.synth.generate(1000, seed=seed)
    mem.add(s.future, ENC, metadata={"log": s.log}, progress=False)
    barrier.wait()  # both have loaded the same version before either saves
    try:
        mem.save(path)
        out.put((seed, "saved"))
    except ConcurrentWriteError as exc:
        out.put((seed, f"refused: {exc}"))


def _save_worker(path: str, seed: int, barrier, out) -> None:
    mem = memory(500 + seed, seed)
    barrier.wait()
    try:
        mem.save(path)
        out.put((seed, "saved"))
    except ConcurrentWriteError as exc:
        out.put((seed, f"refused: {exc}"))


def _run_two(target, path: Path, seeds=(11, 12)) -> dict[int, str]:
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=target, args=(str(path), s, barrier, out)) for s in seeds]
    for p in procs:
        p.start()
    results = dict(out.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    return results


@pytest.mark.parametrize("ext", CONTAINERS)
def test_two_appenders_lose_nothing(tmp_path, ext):
    path = tmp_path / f"m.{ext}"
    base = memory(3000, 10)  # log names as wide as the appenders' (seeds 11, 12): appended in place
    base.save(path)
    results = _run_two(_append_worker, path)
    saved = [s for s, r in results.items() if r == "saved"]
    assert len(saved) == 1, results  # the other one is refused by name, never silently lost
    refused = next(r for r in results.values() if r != "saved")
    assert "changed since this memory was loaded" in refused
    back = trajmem.TrajectoryMemory.load(path, verify=True)
    assert len(back) == 4000
    np.testing.assert_array_equal(back.keys[:3000], base.keys)  # the original rows intact
    mine = trajmem.synth.generate(1000, seed=saved[0]).future
    np.testing.assert_allclose(back.trajectories[3000:], mine, atol=1e-6)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_two_first_savers_one_wins_whole(tmp_path, ext):
    path = tmp_path / f"m.{ext}"
    results = _run_two(_save_worker, path)
    saved = [s for s, r in results.items() if r == "saved"]
    assert len(saved) == 1, results
    assert "holds another memory" in next(r for r in results.values() if r != "saved")
    back = trajmem.TrajectoryMemory.load(path, verify=True)
    np.testing.assert_array_equal(back.keys, memory(500 + saved[0], saved[0]).keys)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_stale_writer_is_refused_and_the_append_survives(tmp_path, ext):
    path = tmp_path / f"m.{ext}"
    memory(300, 1).save(path)
    stale = trajmem.TrajectoryMemory.load(path)
    other = trajmem.TrajectoryMemory.load(path)
    extra = trajmem.synth.generate(50, seed=5)
    other.add(extra.future, ENC, metadata={"log": extra.log}, progress=False)
    other.save(path)  # appended by "another process"
    stale.add(
        trajmem.synth.generate(20, seed=6).future, ENC, metadata={"log": np.full(20, "x")}, progress=False
    )
    with pytest.raises(ConcurrentWriteError, match="changed since"):
        stale.save(path)
    assert len(trajmem.TrajectoryMemory.load(path)) == 350
    fresh = memory(10, 9)
    with pytest.raises(ConcurrentWriteError, match="holds another memory"):
        fresh.save(path)
    fresh.save(path, overwrite=True)  # asked for
    assert len(trajmem.TrajectoryMemory.load(path)) == 10


KILLER = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np, trajmem
    from trajmem.storage import atomic, zarr_store
    path, target, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    mod, name = target.split(":")
    owner = {"atomic": atomic, "zarr_store": zarr_store}[mod]
    real = getattr(owner, name)
    calls = [0]
    def dying(*a, **k):
        calls[0] += 1
        if calls[0] == count:
            os.kill(os.getpid(), signal.SIGKILL)  # die at this named stage
        return real(*a, **k)
    setattr(owner, name, dying)
    s = trajmem.synth.generate(3000, seed=1)
    mem = trajmem.TrajectoryMemory.build(s.future, trajmem.encoders.FourierEncoder(n_bands=4),
                                         metadata={"log": s.log}, progress=False)
    mem.save(path)
    print("finished", flush=True)
    """
)

STAGES = [
    ("zarr_store:_open_group", 1),  # the version group created, nothing in it
    ("zarr_store:write_rows", 1),  # keys half written
    ("zarr_store:write_rows", 3),  # later arrays
    ("atomic:fsync_tree", 1),  # every array written, not yet durable
    ("zarr_store:_write_root", 1),  # the version complete, no pointer yet
    ("atomic:fsync_dir", 3),  # the pointer written, the marker not yet removed
]


@pytest.mark.parametrize("stage,count", STAGES)
def test_first_zarr_save_killed_at_a_stage_is_redone(tmp_path, stage, count):
    path = tmp_path / "m.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.run(
        [sys.executable, "-c", KILLER, str(path), stage, str(count)], env=env, capture_output=True, text=True
    )
    assert child.returncode == -signal.SIGKILL, child.stderr[-2000:]
    assert path.exists()
    want = memory(3000, 1)
    try:  # what the kill left: nothing loadable, or (pointer already written) the whole memory
        back = trajmem.TrajectoryMemory.load(path)
        np.testing.assert_array_equal(back.keys, want.keys)
    except StorageError:
        pass
    want.save(path, overwrite=True)  # the next save replaces what trajmem itself began
    np.testing.assert_array_equal(trajmem.TrajectoryMemory.load(path, verify=True).keys, want.keys)
    from trajmem.storage import zarr_store

    assert not (path / zarr_store.WRITING).exists()  # complete: the marker is gone
    cur = next(p for p in path.iterdir() if p.is_dir())
    (cur / "zarr.json").write_text("{}")  # damage the complete store now
    with pytest.raises(CorruptedFileError, match="damaged memory"):
        memory(10, 2).save(path)  # a damaged memory, not a half-written one: not replaced


def test_an_interrupted_first_save_is_replaced_without_overwrite(tmp_path):
    path = tmp_path / "m.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run(
        [sys.executable, "-c", KILLER, str(path), "zarr_store:write_rows", "2"], env=env, check=False
    )
    with pytest.raises(StorageError):
        trajmem.TrajectoryMemory.load(path)
    memory(50, 3).save(path)  # not "not a trajmem memory": trajmem's own half-written store
    assert len(trajmem.TrajectoryMemory.load(path)) == 50


def test_foreign_zarr_group_and_files_are_never_overwritten(tmp_path):
    import zarr

    path = tmp_path / "data.zarr"
    g = zarr.open_group(str(path), mode="w")
    g.create_array("precious", shape=(4,), dtype="i4")[:] = [1, 2, 3, 4]
    g.attrs["owner"] = "someone"
    for overwrite in (False, True):
        with pytest.raises(ForeignFileError, match="not a trajmem memory"):
            memory(20, 1).save(path, overwrite=overwrite)
    g = zarr.open_group(str(path), mode="r")
    assert g.attrs["owner"] == "someone" and list(g["precious"][:]) == [1, 2, 3, 4]
    text = tmp_path / "notes.h5"
    text.write_text("mine")
    with pytest.raises(ForeignFileError):
        memory(20, 1).save(text, overwrite=True)
    assert text.read_text() == "mine"
    # the two containers agree: a file where a store goes, a directory where a file goes
    (tmp_path / "file.zarr").write_text("x")
    (tmp_path / "dir.h5").mkdir()
    for bad in ("file.zarr", "dir.h5"):
        with pytest.raises(ForeignFileError):
            memory(20, 1).save(tmp_path / bad)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_saving_through_a_symbolic_link_writes_through_it(tmp_path, ext):
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / f"m.{ext}"
    link = tmp_path / f"link.{ext}"
    memory(100, 1).save(target)
    link.symlink_to(target)
    mem = trajmem.TrajectoryMemory.load(link)
    extra = trajmem.synth.generate(10, seed=2)
    mem.add(extra.future, ENC, metadata={"log": extra.log}, progress=False)
    mem.save(link)  # an append through the link
    full = memory(30, 3)
    full.save(link, overwrite=True)  # a full rewrite through the link
    assert link.is_symlink() and os.path.realpath(link) == str(target)
    np.testing.assert_array_equal(trajmem.TrajectoryMemory.load(target).keys, full.keys)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_a_damaged_memory_is_not_replaced_unless_asked(tmp_path, ext):
    path = tmp_path / f"m.{ext}"
    memory(400, 1).save(path)
    if ext == "h5":
        with open(path, "r+b") as f:
            f.truncate(path.stat().st_size // 2)
    else:
        cur = next(p for p in path.iterdir() if p.is_dir())
        (cur / "zarr.json").write_text("{}")
    with pytest.raises(StorageError):
        trajmem.TrajectoryMemory.load(path)
    with pytest.raises(CorruptedFileError, match="damaged memory"):
        memory(10, 2).save(path)
    memory(10, 2).save(path, overwrite=True)
    assert len(trajmem.TrajectoryMemory.load(path)) == 10


@pytest.mark.parametrize("ext", CONTAINERS)
def test_bad_save_targets_and_arguments_get_named_errors(tmp_path, ext):
    mem = memory(20, 1)
    with pytest.raises(StorageError, match="does not exist"):
        mem.save(tmp_path / "missing" / f"m.{ext}")
    assert not (tmp_path / "missing").exists()
    for bad in (-1, 2.5, True, "10"):
        with pytest.raises(ConfigError, match="reserve"):
            mem.save(tmp_path / f"m.{ext}", reserve=bad)


def test_a_held_writer_lock_is_a_named_error(tmp_path, monkeypatch):
    from filelock import FileLock

    from trajmem.storage.lock import lock_path

    path = tmp_path / "m.h5"
    memory(20, 1).save(path)
    monkeypatch.setenv("TRAJMEM_LOCK_TIMEOUT", "0.05")
    held = FileLock(str(lock_path(path)))
    child = subprocess.Popen(  # another process holds the lock until told to let go
        [sys.executable, "-c", "import sys; from filelock import FileLock; l = FileLock(sys.argv[1]); "
         "l.acquire(); print('held', flush=True); sys.stdin.readline()", str(lock_path(path))],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert child.stdout.readline().strip() == "held"
        mem = trajmem.TrajectoryMemory.load(path)
        with pytest.raises(ConcurrentWriteError, match="held the lock"):
            mem.save(path)
    finally:
        child.communicate("go\n", timeout=30)
    mem.save(path)  # released when its holder let go
    del held


def _rewrite_consistently(path: Path, edit_header=None, edit_keys=None) -> None:
    """Edit an HDF5 memory as a hostile user would: change the keys and/or the header, then
    recompute every checksum so that the file passes its own integrity checks."""
    from dataclasses import replace

    import h5py

    from trajmem.storage import hdf5
    from trajmem.storage.schema import block_checksums

    header, f = hdf5.read_header(path)
    f.close()
    with h5py.File(path, "r+", locking=False) as f:
        if edit_keys is not None:
            keys = f["keys"][: header.n]
            edit_keys(keys)
            f["keys"][: header.n] = keys
            spec = header.arrays["keys"]
            new_spec = replace(spec, checksums=tuple(block_checksums(keys, spec.block_rows)))
            header = replace(header, arrays={**header.arrays, "keys": new_spec})
        if edit_header is not None:
            header = edit_header(header)
        slot = f["header"].shape[1]
        packed = hdf5._pack(replace(header, seq=header.seq + 1), slot)
        f["header"][0] = packed
        f["header"][1] = packed


@pytest.mark.parametrize(
    "edit,why",
    [
        (
            dict(edit_header=lambda h: __import__("dataclasses").replace(h, normalization="per_token")),
            "unit key",
        ),
        (
            dict(
                edit_header=lambda h: __import__("dataclasses").replace(h, fingerprint="sha256:" + "0" * 64)
            ),
            "fingerprint",
        ),
        (dict(edit_keys=lambda k: k.__setitem__((7, 3), np.nan)), "NaN"),
        (dict(edit_keys=lambda k: k.__setitem__(11, 0.0)), "not a unit key"),
        (dict(edit_keys=lambda k: k.__setitem__(5, k[5] * 2)), "not a unit key"),
    ],
)
@pytest.mark.parametrize("mmap", [False, True])
def test_load_checks_what_the_header_claims_against_the_data(tmp_path, edit, why, mmap):
    path = tmp_path / "m.h5"
    s = trajmem.synth.generate(300, seed=1)
    # coordinate keys: their tokens differ in norm, so "flat" and "per_token" keys differ
    trajmem.TrajectoryMemory.build(s.future, trajmem.encoders.CoordinateEncoder(), progress=False).save(path)
    _rewrite_consistently(path, **edit)
    with pytest.raises(CorruptedFileError, match=why):
        trajmem.TrajectoryMemory.load(path, mmap=mmap)  # verify=True: every row
    if "edit_keys" in edit and not mmap:
        # without verification a sample of rows is checked (here: every row of a small memory)
        with pytest.raises(CorruptedFileError, match=why):
            trajmem.TrajectoryMemory.load(path, verify=False)


def test_threads_adding_the_same_index_to_a_saved_memory(tmp_path):
    pytest.importorskip("faiss")
    from concurrent.futures import ThreadPoolExecutor

    path = tmp_path / "m.h5"
    memory(600, 1).save(path)
    mems = [trajmem.TrajectoryMemory.load(path) for _ in range(4)]
    barrier = __import__("threading").Barrier(4)

    def add(m):
        barrier.wait()  # all four at once
        m.add_index("faiss:HNSW32", directory=True)
        return m.search(trajmem.Query(m.keys[:3], m.fingerprint), 10, index="faiss:HNSW32").ids

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(add, mems))
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])
    again = trajmem.TrajectoryMemory.load(path)
    again.add_index("faiss:HNSW32")  # the saved file and sidecar agree: loaded, not rebuilt
    files = sorted(p.name for p in (tmp_path / "m.h5.indexes").iterdir() if not p.name.startswith("."))
    assert len(files) == 2 and any(f.endswith(".faiss") for f in files)


FULL_DISK = textwrap.dedent(
    """
    import resource, signal, sys
    import trajmem
    path, limit = sys.argv[1], int(sys.argv[2])
    s = trajmem.synth.generate(20000, seed=3)
    big = trajmem.TrajectoryMemory.build(s.future, trajmem.encoders.FourierEncoder(n_bands=4), progress=False)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail (EFBIG), as on a full disk
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    try:
        big.save(path, overwrite=True)
    except trajmem.errors.StorageError as exc:
        print("refused:", exc)
    """
)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_a_write_that_fails_midway_is_a_named_error_and_keeps_the_old_memory(tmp_path, ext):
    path = tmp_path / f"m.{ext}"
    old = memory(200, 1)
    old.save(path)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", FULL_DISK, str(path), str(1 << 20)], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("refused:") and "failed while writing" in out.stdout, out.stdout
    assert "File too large" in out.stdout or "EFBIG" in out.stdout or "errno" in out.stdout.lower()
    back = trajmem.TrajectoryMemory.load(path, verify=True)
    np.testing.assert_array_equal(back.keys, old.keys)
    leftovers = [p.name for p in tmp_path.iterdir() if ".trajmem-tmp-" in p.name]
    assert not leftovers
