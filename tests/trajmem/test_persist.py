"""Saving and loading: round trips, appends, errors, concurrent readers."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConfigError, StorageError
from trajmem.storage import CorruptedFileError, ForeignFileError, UnsupportedVersionError

ENC = FourierEncoder()
CONTAINERS = ["h5", "zarr"]
REPO = Path(__file__).resolve().parents[2]


def make_memory(n=600, seed=42, counts=False):
    s = trajmem.synth.generate(n, seed=seed)
    traj = np.concatenate([s.future, s.future[:20]]) if counts else s.future
    meta = {"log": np.concatenate([s.log, s.log[:20]]) if counts else s.log}
    meta["t"] = np.arange(len(traj), dtype=np.float64) * 0.5
    return trajmem.TrajectoryMemory.build(
        traj, ENC, metadata=meta, dedup="exact" if counts else None, progress=False
    )


QUERY = trajmem.Query(ENC.encode(trajmem.synth.generate(8, seed=7).future), ENC.fingerprint)


def same_results(a, b, k=25):
    ra, rb = a.search(QUERY, k), b.search(QUERY, k)
    np.testing.assert_array_equal(ra.ids, rb.ids)
    np.testing.assert_array_equal(ra.scores, rb.scores)
    np.testing.assert_array_equal(ra.trajectories, rb.trajectories)
    for c in ra.metadata:
        np.testing.assert_array_equal(ra.metadata[c], rb.metadata[c])


@pytest.mark.parametrize("ext", CONTAINERS)
@pytest.mark.parametrize("mmap", [True, False])
@pytest.mark.parametrize("counts", [False, True])
def test_round_trip_is_bit_identical(tmp_path, ext, mmap, counts):
    mem = make_memory(counts=counts)
    path = tmp_path / f"m.{ext}"
    mem.save(path)
    back = trajmem.TrajectoryMemory.load(path, mmap=mmap)
    assert isinstance(back.keys, np.memmap) == mmap  # zarr: through a spill file
    np.testing.assert_array_equal(back.keys, mem.keys)
    np.testing.assert_array_equal(back.ids, mem.ids)
    assert back.fingerprint == mem.fingerprint and back.encoder_config == mem.encoder_config
    assert back.latent_shape == mem.latent_shape and back.normalization == mem.normalization
    if counts:
        np.testing.assert_array_equal(back.counts, mem.counts)
    same_results(mem, back)
    with pytest.raises(trajmem.errors.FingerprintMismatchError):
        back.search(trajmem.Query(QUERY.latents, "sha256:other"), 3)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_inspect_reads_only_the_header(tmp_path, ext):
    mem = make_memory()
    path = tmp_path / f"m.{ext}"
    mem.save(path)
    info = trajmem.TrajectoryMemory.inspect(path)
    assert info.n == len(mem) and info.dim == mem.dim and info.horizon == 8
    assert info.fingerprint == mem.fingerprint and info.metadata_columns == ["log", "t"]
    assert info.encoder["class"] == "trajmem.encoders.FourierEncoder"
    out = subprocess.run(
        [sys.executable, "-m", "trajmem.cli", "info", str(path), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(out.stdout)["n"] == len(mem)


def key_bytes_h5(path, n):
    with h5py.File(path, "r") as f:
        off = f["keys"].id.get_offset()
        d = f["keys"].shape[1]
    with open(path, "rb") as fh:
        fh.seek(off)
        return fh.read(n * d * 4)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_append_does_not_rewrite_existing_keys(tmp_path, ext):
    mem = make_memory(n=500)
    path = tmp_path / f"m.{ext}"
    mem.save(path)
    extra = trajmem.synth.generate(300, seed=9)
    if ext == "h5":
        before, inode = key_bytes_h5(path, len(mem)), path.stat().st_ino
    else:
        chunk_files = sorted((path / "v000001" / "keys" / "c").rglob("*"))
        inodes = {p.relative_to(path / "v000001"): p.stat().st_ino for p in chunk_files if p.is_file()}
    loaded = trajmem.TrajectoryMemory.load(path)
    loaded.add(extra.future, ENC, metadata={"log": extra.log, "t": np.zeros(300)}, progress=False)
    loaded.save(path)
    if ext == "h5":
        assert path.stat().st_ino == inode  # appended in place, not rewritten
        assert key_bytes_h5(path, len(mem)) == before
    else:
        for rel, ino in inodes.items():  # full chunks are the same files (hard links)
            new = path / "v000002" / rel
            if new.exists():
                assert new.stat().st_ino == ino
    again = trajmem.TrajectoryMemory.load(path)
    assert len(again) == 800
    at_once = trajmem.TrajectoryMemory.build(
        np.concatenate([mem.trajectories, extra.future]),
        ENC,
        metadata={
            "log": np.concatenate([mem.metadata["log"], extra.log]),
            "t": np.concatenate([mem.metadata["t"], np.zeros(300)]),
        },
        progress=False,
    )
    same_results(again, at_once, k=60)
    # a second append on the reloaded memory works too
    again.add(extra.future[:5] + 1.0, ENC, metadata={"log": extra.log[:5], "t": np.ones(5)}, progress=False)
    again.save(path)
    assert len(trajmem.TrajectoryMemory.load(path)) == 805


def test_append_with_many_blocks_keeps_checksums_right(tmp_path, monkeypatch):
    from trajmem.storage import schema

    monkeypatch.setattr(schema, "BLOCK_BYTES", 4096)  # several blocks, a partial last one
    mem = make_memory(n=300)
    for ext in CONTAINERS:
        path = tmp_path / f"m.{ext}"
        mem.save(path)
        m = trajmem.TrajectoryMemory.load(path)
        extra = trajmem.synth.generate(37, seed=3)
        m.add(extra.future, ENC, metadata={"log": extra.log, "t": np.zeros(37)}, progress=False)
        m.save(path)
        back = trajmem.TrajectoryMemory.load(path, verify=True)
        same_results(m, back)


def test_save_elsewhere_writes_a_full_copy(tmp_path):
    mem = make_memory()
    mem.save(tmp_path / "a.h5")
    mem.add(
        trajmem.synth.generate(3, seed=1).future,
        ENC,
        metadata={"log": ["x"] * 3, "t": np.zeros(3)},
        progress=False,
    )
    mem.save(tmp_path / "b.zarr")
    same_results(trajmem.TrajectoryMemory.load(tmp_path / "b.zarr"), mem)
    assert trajmem.TrajectoryMemory.inspect(tmp_path / "a.h5").n == len(mem) - 3


def test_append_outgrowing_reserve_rewrites(tmp_path):
    mem = make_memory(n=200)
    path = tmp_path / "m.h5"
    mem.save(path, reserve=10)
    extra = trajmem.synth.generate(50, seed=5)
    mem.add(extra.future, ENC, metadata={"log": extra.log, "t": np.zeros(50)}, progress=False)
    mem.save(path)
    same_results(trajmem.TrajectoryMemory.load(path), mem)


# -- errors ------------------------------------------------------------------------------
def test_missing_and_unknown_paths(tmp_path):
    with pytest.raises(StorageError, match="does not exist"):
        trajmem.TrajectoryMemory.load(tmp_path / "none.h5")
    with pytest.raises(StorageError, match="does not exist"):
        trajmem.TrajectoryMemory.load(tmp_path / "none.zarr")
    with pytest.raises(ConfigError, match="container"):
        make_memory(50).save(tmp_path / "m.pkl")


def test_foreign_files(tmp_path):
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(ForeignFileError, match="not a readable HDF5"):
        trajmem.TrajectoryMemory.load(tmp_path / "text.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(ForeignFileError, match="not a trajmem memory"):
        trajmem.TrajectoryMemory.load(tmp_path / "other.h5")
    import zarr

    zarr.open_group(str(tmp_path / "other.zarr"), mode="w").create_array("x", shape=(3,), dtype="f4")
    with pytest.raises(ForeignFileError, match="not a trajmem memory"):
        trajmem.TrajectoryMemory.load(tmp_path / "other.zarr")
    (tmp_path / "plain.zarr").mkdir()
    with pytest.raises(ForeignFileError, match="not a zarr v3 store"):
        trajmem.TrajectoryMemory.load(tmp_path / "plain.zarr")
    with pytest.raises(ForeignFileError, match="refusing to overwrite"):
        make_memory(50).save(tmp_path / "other.h5")  # the user's own HDF5 file survives
    with h5py.File(tmp_path / "other.h5", "r") as f:
        assert "x" in f
    with pytest.raises(ForeignFileError, match="refusing to overwrite"):
        make_memory(50).save(tmp_path / "text.h5")
    (tmp_path / "plain.zarr" / "precious.txt").write_text("user data")
    with pytest.raises(ForeignFileError, match="refusing to overwrite"):
        make_memory(50).save(tmp_path / "plain.zarr")
    assert (tmp_path / "plain.zarr" / "precious.txt").read_text() == "user data"


def _rewrite_header(path, mutate):
    from trajmem.storage import hdf5

    header, f = hdf5.read_header(path)
    slot = f["header"].shape[1]
    f.close()
    d = json.loads(header.to_json())
    mutate(d)
    body = json.dumps(d).encode()
    raw = hdf5._SLOT_HEAD.pack(hdf5._MAGIC, d["seq"], len(body), trajmem.storage.schema.crc32c(body)) + body
    with h5py.File(path, "r+") as f:
        buf = np.zeros(slot, np.uint8)
        buf[: len(raw)] = np.frombuffer(raw, np.uint8)
        f["header"][0] = buf
        f["header"][1] = buf


def test_newer_version_is_refused(tmp_path):
    path = tmp_path / "m.h5"
    make_memory(50).save(path)
    _rewrite_header(path, lambda d: d.update(version=99))
    with pytest.raises(UnsupportedVersionError, match="version 99.*upgrade"):
        trajmem.TrajectoryMemory.load(path)
    zpath = tmp_path / "m.zarr"
    make_memory(50).save(zpath)
    meta = zpath / "v000001" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["trajmem_header"]["version"] = 7
    meta.write_text(json.dumps(doc))
    with pytest.raises(UnsupportedVersionError, match="version 7"):
        trajmem.TrajectoryMemory.inspect(zpath)


def test_header_that_lies_about_shapes(tmp_path):
    path = tmp_path / "m.h5"
    make_memory(50).save(path)
    _rewrite_header(path, lambda d: d["arrays"]["keys"].update(row_shape=[128]))
    with pytest.raises(CorruptedFileError, match="keys"):
        trajmem.TrajectoryMemory.load(path)


def test_corrupted_keys_are_caught(tmp_path):
    mem = make_memory()
    path = tmp_path / "m.h5"
    mem.save(path)
    with h5py.File(path, "r") as f:
        off = f["keys"].id.get_offset()
    with open(path, "r+b") as fh:
        fh.seek(off + 1000)
        b = fh.read(1)
        fh.seek(off + 1000)
        fh.write(bytes([b[0] ^ 0x10]))
    with pytest.raises(CorruptedFileError, match="'keys' is corrupted.*rows 0"):
        trajmem.TrajectoryMemory.load(path)
    trajmem.TrajectoryMemory.load(path, verify=False)  # only when the caller asks


def test_truncated_file(tmp_path):
    path = tmp_path / "m.h5"
    make_memory().save(path)
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.truncate(size // 2)
    with pytest.raises(StorageError):
        trajmem.TrajectoryMemory.load(path)


def test_missing_chunk_is_an_error_not_a_fill_value(tmp_path):
    path = tmp_path / "m.zarr"
    make_memory(3000).save(path)
    chunk = path / "v000001" / "ids" / "c" / "0"
    chunk.unlink()
    with pytest.raises(CorruptedFileError, match="'ids' is missing chunk"):
        trajmem.TrajectoryMemory.load(path, verify=False)


def test_a_version_removed_mid_read_is_read_again_not_as_zeros(tmp_path, monkeypatch):
    """The race of a reader with a writer's clean-up, made deterministic: the version being read
    loses its chunks after the reader checked them (zarr would read them as fill values) and two
    newer versions are saved meanwhile. The reader starts over on the current one."""
    from trajmem.storage import zarr_store

    path = tmp_path / "m.zarr"
    a, b = make_memory(400, seed=1), make_memory(450, seed=2)
    a.save(path)
    real = zarr_store._missing_chunks
    last = list(zarr_store.read_header(path)[0].arrays)[-1]  # no later array would notice
    raced = []

    def missing_then_removed(adir, z):
        found = real(adir, z)
        if not raced and adir.relative_to(adir.parents[len(Path(last).parts) - 1]).as_posix() == last:
            raced.append(adir.parent.name)
            b.save(path, overwrite=True)
            a.save(path, overwrite=True)
            b.save(path, overwrite=True)  # the version being read is now deleted
        return found

    monkeypatch.setattr(zarr_store, "_missing_chunks", missing_then_removed)
    got = trajmem.TrajectoryMemory.load(path, verify=False)  # without checksums: no silent zeros
    assert raced and not (path / raced[0]).exists()
    same_results(got, b)


def test_partially_written_files_are_ignored(tmp_path):
    mem = make_memory()
    path = tmp_path / "m.h5"
    mem.save(path)
    # a temporary sibling left by a writer that died, and a zarr version never made current
    dead = path.with_name(".m.h5.trajmem-tmp-999999-deadbeef")
    dead.write_bytes(b"partial")
    same_results(trajmem.TrajectoryMemory.load(path), mem)
    mem.save(path)  # the next save cleans it up
    assert not dead.exists()
    zpath = tmp_path / "m.zarr"
    mem.save(zpath)
    (zpath / "v000009").mkdir()
    (zpath / "v000009" / "zarr.json").write_text("{garbage")
    same_results(trajmem.TrajectoryMemory.load(zpath), mem)


# -- concurrent readers -----------------------------------------------------------------
READER = textwrap.dedent(
    """
    import sys, numpy as np, trajmem
    path, reps = sys.argv[1], int(sys.argv[2])
    q = trajmem.Query(np.load(sys.argv[3]), sys.argv[4])
    out = []
    for _ in range(reps):
        m = trajmem.TrajectoryMemory.load(path)
        r = m.search(q, 10)
        out.append(int(len(m)))
    print(sorted(set(out)))
    """
)


@pytest.mark.parametrize("ext", CONTAINERS)
def test_two_readers_and_a_writer(tmp_path, ext):
    path = tmp_path / f"m.{ext}"
    a, b = make_memory(400, seed=1), make_memory(450, seed=2)
    a.save(path)
    qfile = tmp_path / "q.npy"
    np.save(qfile, QUERY.latents)
    cmd = [sys.executable, "-c", READER, str(path), "15", str(qfile), ENC.fingerprint]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    readers = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        for _ in range(2)
    ]
    for i in range(6):  # the writer replaces the memory while they read
        (a if i % 2 else b).save(path, overwrite=True)
    for p in readers:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        assert set(json.loads(out.strip())) <= {400, 450}
