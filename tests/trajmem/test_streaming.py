"""Memories larger than RAM, at small scale: keys that are already unit and read-only are used
where they lie (a memory map stays on disk), and appends write into reserved room instead of
copying the rows already in the memory."""

import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import trajmem
from trajmem.keys import normalize

FP = "test:streaming"


def unit_keys(n, d, seed=42):
    k = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
    return normalize(k, "flat", (1, d))


def trajectories(n, seed=42):
    rng = np.random.default_rng(seed)
    t = np.zeros((n, 8, 3), np.float32)
    t[..., 0] = np.cumsum(rng.uniform(0.5, 5, (n, 8)), axis=1)
    return t


def test_normalize_returns_read_only_unit_keys_as_they_are_and_copies_the_rest():
    k = unit_keys(300, 64)
    k.setflags(write=False)
    assert normalize(k, "flat", (1, 64)) is k or np.shares_memory(normalize(k, "flat", (1, 64)), k)
    writable = k.copy()
    out = normalize(writable, "flat", (1, 64))
    assert not np.shares_memory(out, writable)  # the caller may change its array later
    np.testing.assert_array_equal(out, writable)
    mixed = k.copy()
    mixed[250] *= 3.0  # one row not unit: a copy, every other row bit for bit
    mixed.setflags(write=False)
    out = normalize(mixed, "flat", (1, 64))
    assert not np.shares_memory(out, mixed)
    np.testing.assert_array_equal(np.delete(out, 250, 0), np.delete(k, 250, 0))
    np.testing.assert_allclose(out[250], k[250], rtol=1e-6)


def test_a_memory_from_a_memory_map_keeps_its_keys_on_disk(tmp_path):
    n, d = 24_000, 1024  # 98 MB of keys
    path = tmp_path / "keys.npy"
    mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(n, d))
    for s in range(0, n, 4000):
        mm[s : s + 4000] = unit_keys(min(4000, n - s), d, seed=s)
    mm.flush()
    del mm
    keys = np.load(path, mmap_mode="r")
    traj = trajectories(n)
    tracemalloc.start()
    mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint=FP)
    res = mem.search(trajmem.Query(np.asarray(keys[:2]), FP), 5)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < keys.nbytes / 4, f"peak {peak / 1e6:.1f} MB for {keys.nbytes / 1e6:.0f} MB of keys"
    assert np.shares_memory(mem._store.keys, keys)
    assert res.ids[:, 0].tolist() == [0, 1]
    import mmap

    if hasattr(mmap, "MADV_RANDOM") and Path("/proc/self/maps").exists():
        gather = mem._store.gather_keys()  # a twin of the same file, for gathers without read-ahead
        assert gather is not mem._store.keys and not np.shares_memory(gather, keys)
        np.testing.assert_array_equal(gather[[5, 17_000, 3]], keys[[5, 17_000, 3]])
    # the path replaced by another file before a twin is made: none is (other bytes), results hold
    again = trajmem.TrajectoryMemory.from_keys(np.load(path, mmap_mode="r"), traj, fingerprint=FP)
    other = tmp_path / "other.npy"
    np.save(other, unit_keys(n, d, seed=99))
    os.replace(other, path)
    assert again._store.gather_keys() is again._store.keys
    np.testing.assert_array_equal(again.search(trajmem.Query(np.asarray(keys[:2]), FP), 5).ids, res.ids)


def test_appends_write_into_reserved_room_and_never_move_existing_rows():
    d = 32
    k0, k1, k2 = unit_keys(500, d, 1), unit_keys(300, d, 2), unit_keys(200, d, 3)
    t = trajectories(1000)
    mem = trajmem.TrajectoryMemory.from_keys(k0, t[:500], fingerprint=FP, metadata={"log": ["a"] * 500})
    mem.add_keys(k1, t[500:800], fingerprint=FP, metadata={"log": ["bb"] * 300})
    after_one = mem._store
    mem.add_keys(k2, t[800:], fingerprint=FP, metadata={"log": ["ccc"] * 200})  # a wider string dtype
    after_two = mem._store
    assert np.shares_memory(after_one.keys, after_two.keys)  # the second append copied nothing
    assert np.shares_memory(after_one.trajectories, after_two.trajectories)
    assert len(after_one.keys) == 800 and not after_one.keys.flags.writeable  # the old snapshot holds
    whole = trajmem.TrajectoryMemory.from_keys(
        np.concatenate([k0, k1, k2]),
        t,
        fingerprint=FP,
        metadata={"log": ["a"] * 500 + ["bb"] * 300 + ["ccc"] * 200},
    )
    q = trajmem.Query(unit_keys(7, d, 9), FP)
    a, b = (
        mem.search(q, 20, exclude={"log": np.array(["bb"] * 7)}),
        whole.search(q, 20, exclude={"log": np.array(["bb"] * 7)}),
    )
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert mem._store.metadata["log"][-1] == "ccc" and mem._store.ids.tolist() == list(range(1000))


def test_a_failed_append_leaves_the_memory_and_its_room_usable():
    d = 16
    mem = trajmem.TrajectoryMemory.from_keys(unit_keys(100, d), trajectories(100), fingerprint=FP)
    mem.add_keys(unit_keys(10, d, 2), trajectories(10), fingerprint=FP)
    before = mem._store
    with pytest.raises(trajmem.errors.DuplicateIdError):
        mem.add_keys(unit_keys(5, d, 3), trajectories(5), fingerprint=FP, ids=[0, 200, 201, 202, 203])
    assert mem._store is before and len(mem) == 110
    mem.add_keys(unit_keys(5, d, 4), trajectories(5), fingerprint=FP)
    assert len(mem) == 115 and mem._store.ids[-1] == 114


@pytest.mark.parametrize("batch", [1, 7])
def test_the_blocked_reduced_scan_returns_the_dense_shortlists(batch):
    from trajmem.index.filters import RowFilter
    from trajmem.index.reduced import ReducedIndex

    pytest.importorskip("sklearn")
    rng = np.random.default_rng(42)
    basis = rng.standard_normal((12, 64))  # keys near a 12-dim subspace, as trajectory keys are
    keys = rng.standard_normal((9000, 12)) @ basis + 1e-3 * rng.standard_normal((9000, 64))
    keys = keys.astype(np.float32)
    keys[5000:5050] = keys[100]  # duplicated keys: ties at the shortlist's edge join together
    keys = normalize(keys, "flat", (1, 64))
    idx = ReducedIndex.build(keys, dim=16, alpha=3.0)
    q = np.ascontiguousarray(keys[rng.integers(0, 9000, batch)])
    excl = RowFilter(rows=tuple(np.sort(rng.choice(9000, 500, replace=False)) for _ in range(batch)))
    for k in (1, 40, 300):
        for row_filter in (None, excl):
            a = idx.shortlists(q, k, row_filter=row_filter)
            b = idx.dense_shortlists(q, k, row_filter=row_filter)
            for ra, rb, la, lb in zip(a, b, a.likely, b.likely):
                np.testing.assert_array_equal(ra, rb)
                np.testing.assert_array_equal(la, lb)
    mem = trajmem.TrajectoryMemory.from_keys(keys, trajectories(9000), fingerprint=FP)
    mem.add_index("reduced", dim=16, alpha=3.0)
    query = trajmem.Query(q, FP)
    exact, fast = mem.search(query, 50), mem.search(query, 50, index="reduced")
    np.testing.assert_array_equal(exact.ids, fast.ids)  # the canonical re-score: bit-identical
    np.testing.assert_array_equal(exact.scores, fast.scores)


def test_gathers_from_a_memory_mapped_file_go_through_a_random_access_twin(tmp_path):
    import mmap

    if not hasattr(mmap, "MADV_RANDOM"):
        pytest.skip("this platform has no madvise(MADV_RANDOM)")
    keys = unit_keys(5000, 128)
    mem = trajmem.TrajectoryMemory.from_keys(keys, trajectories(5000), fingerprint=FP)
    path = tmp_path / "m.h5"
    mem.save(path)
    back = trajmem.TrajectoryMemory.load(path, mmap=True)
    scan, gather = back._store.keys, back._store.gather_keys()
    assert isinstance(scan, np.memmap) and gather is not scan and not np.shares_memory(gather, scan)
    rows = np.random.default_rng(42).choice(5000, 300, replace=False)
    np.testing.assert_array_equal(gather[rows], scan[rows])
    np.testing.assert_array_equal(gather, keys)
    # a gather asks for all its rows at once (MADV_WILLNEED), nearby rows as one range
    from trajmem.storage.random_access import prefetch

    if hasattr(mmap, "MADV_WILLNEED"):
        assert prefetch(gather, np.arange(10)) == 1  # 10 adjacent rows of 512 B: one range
        assert prefetch(gather, np.array([0, 4999])) == 2  # 2.5 MB apart: two
        assert 1 <= prefetch(gather, np.sort(rows)) <= len(rows)
    assert prefetch(keys, np.arange(10)) == 0  # an array in RAM: nothing to ask for
    q = trajmem.Query(unit_keys(9, 128, 7), FP)
    a, b = back.search(q, 40), mem.search(q, 40)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.scores, b.scores)
    # the file replaced under the loaded memory: both maps keep showing the bytes it loaded
    other = trajmem.TrajectoryMemory.from_keys(unit_keys(5000, 128, 3), trajectories(5000), fingerprint=FP)
    other.save(path, overwrite=True)
    np.testing.assert_array_equal(back._store.gather_keys()[rows], keys[rows])
    np.testing.assert_array_equal(back.search(q, 40).ids, b.ids)


def test_a_zarr_memory_loads_its_keys_through_an_unlinked_spill_file(tmp_path, monkeypatch):
    """zarr chunks carry a checksum codec, so they cannot be mapped in place: a load with
    mmap=True streams the keys chunk by chunk into an unlinked file of the spill directory and
    maps that — peak traced memory well below the keys, nothing left in the directory, the same
    answers as a load into RAM. The default spills only large keys."""
    from trajmem.storage import zarr_store

    n, d = 24_000, 1024  # 98 MB of keys, in 16 MB chunks
    keys = unit_keys(n, d)
    mem = trajmem.TrajectoryMemory.from_keys(keys, trajectories(n), fingerprint=FP)
    mem.save(tmp_path / "m.zarr")
    spill = tmp_path / "spill"
    monkeypatch.setenv("TRAJMEM_SPILL", str(spill))
    tracemalloc.start()
    mapped = trajmem.TrajectoryMemory.load(tmp_path / "m.zarr", mmap=True)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert isinstance(mapped.keys, np.memmap) and not mapped.keys.flags.writeable
    # a chunk and its decoded copy at a time, whatever the number of rows
    assert peak < 48e6 < keys.nbytes / 2, f"traced peak {peak / 1e6:.1f} MB for {keys.nbytes / 1e6:.0f} MB"
    assert list(spill.iterdir()) == []  # unlinked as soon as mapped
    in_ram = trajmem.TrajectoryMemory.load(tmp_path / "m.zarr", mmap=False)
    assert not isinstance(in_ram.keys, np.memmap)
    q = trajmem.Query(keys[[5, 700, 23_999]], FP)
    a, b = mapped.search(q, 20), in_ram.search(q, 20)
    assert np.array_equal(a.ids, b.ids) and np.array_equal(a.scores, b.scores)
    assert not isinstance(trajmem.TrajectoryMemory.load(tmp_path / "m.zarr").keys, np.memmap)  # small
    monkeypatch.setattr(zarr_store, "SPILL_BYTES", 1 << 20)
    assert isinstance(trajmem.TrajectoryMemory.load(tmp_path / "m.zarr").keys, np.memmap)
    (tmp_path / "not-a-dir").write_text("x")
    monkeypatch.setenv("TRAJMEM_SPILL", str(tmp_path / "not-a-dir"))
    with pytest.raises(trajmem.errors.StorageError, match="cannot spill .*array .keys.*TRAJMEM_SPILL"):
        trajmem.TrajectoryMemory.load(tmp_path / "m.zarr", mmap=True)


def test_appends_to_a_memory_mapped_memory_grow_a_spill_file_not_ram(tmp_path, monkeypatch):
    """A memory whose keys lie in a memory map (larger than RAM) appends into a spill file on
    disk: the existing keys are copied into it once in bounded chunks (traced memory stays far
    below the keys), later appends write into its capacity (the same buffer), searches and the
    saved file see every row, and the spill directory is left empty."""
    n, d = 24_000, 1024  # 98 MB of keys
    keys = unit_keys(n, d)
    trajmem.TrajectoryMemory.from_keys(keys, trajectories(n), fingerprint=FP).save(tmp_path / "m.h5")
    spill = tmp_path / "spill"
    monkeypatch.setenv("TRAJMEM_SPILL", str(spill))
    mem = trajmem.TrajectoryMemory.load(tmp_path / "m.h5")
    assert isinstance(mem.keys, np.memmap)
    more = unit_keys(500, d, seed=7)
    tracemalloc.start()
    mem.add_keys(more, trajectories(500, seed=7), fingerprint=FP)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < keys.nbytes / 4, f"traced peak {peak / 1e6:.1f} MB for {keys.nbytes / 1e6:.0f} MB of keys"
    first = mem.keys
    assert isinstance(first, np.memmap) and len(first) == n + 500 and list(spill.iterdir()) == []
    mem.add_keys(unit_keys(300, d, seed=8), trajectories(300, seed=8), fingerprint=FP)
    assert np.shares_memory(mem.keys[:1], first[:1])  # into the same room: nothing copied again
    np.testing.assert_array_equal(mem.keys[:n], keys)
    np.testing.assert_array_equal(mem.keys[n : n + 500], more)
    q = trajmem.Query(more[[3, 499]], FP)
    assert mem.search(q, 1).ids[:, 0].tolist() == [n + 3, n + 499]
    mem.save(tmp_path / "m.h5")  # appends the new rows into the file's reserved room
    back = trajmem.TrajectoryMemory.load(tmp_path / "m.h5")
    assert len(back) == n + 800 and np.array_equal(back.search(q, 1).ids, mem.search(q, 1).ids)


def test_spilled_and_appended_keys_gather_through_a_random_access_twin(tmp_path, monkeypatch):
    """Keys in a spill file (a zarr load, or appends to a memory-mapped memory) have no path
    to open again: the spill file's own twin (MADV_RANDOM) serves their gathers and prefetches,
    also for the leading rows a room's capacity holds."""
    from trajmem.storage.random_access import mapped, prefetch

    monkeypatch.setenv("TRAJMEM_SPILL", str(tmp_path / "spill"))
    keys = unit_keys(3000, 256)
    trajmem.TrajectoryMemory.from_keys(keys, trajectories(3000), fingerprint=FP).save(tmp_path / "m.zarr")
    mem = trajmem.TrajectoryMemory.load(tmp_path / "m.zarr", mmap=True)
    g = mem._store.gather_keys()
    assert g is not mem.keys and mapped(g) and prefetch(g, np.arange(5)) == 1
    np.testing.assert_array_equal(g, keys)
    mem.add_keys(unit_keys(40, 256, seed=9), trajectories(40, seed=9), fingerprint=FP)
    g = mem._store.gather_keys()  # the leading 3,040 rows of the room's twin
    assert g is not mem.keys and mapped(g) and len(g) == 3040
    np.testing.assert_array_equal(g, mem.keys)
    q = trajmem.Query(keys[[1, 2999]], FP)
    assert mem.search(q, 1).ids[:, 0].tolist() == [1, 2999]


def test_releasing_a_maps_pages_keeps_every_value_and_spares_private_maps(tmp_path):
    """``release`` drops a shared file map's pages (read-only or written: the values live in the
    file), never a copy-on-write map's (its changes exist only in this process), and ignores
    arrays in ordinary memory."""
    from trajmem.storage.random_access import file_mapped, release

    keys = unit_keys(300, 64)
    path = tmp_path / "k.npy"
    np.save(path, keys)
    ro = np.load(path, mmap_mode="r")
    assert file_mapped(ro) and file_mapped(ro[10:20]) and not file_mapped(keys)
    assert release(ro) >= ro.nbytes
    np.testing.assert_array_equal(ro, keys)
    rw = np.load(path, mmap_mode="r+")
    rw[5] = 0.5  # written through a shared map: the file holds it
    assert release(rw) >= rw.nbytes
    assert (rw[5] == 0.5).all()
    cow = np.load(path, mmap_mode="c")
    cow[7] = 2.0  # a private change
    assert release(cow) == 0
    assert (cow[7] == 2.0).all()
    assert release(keys) == 0
