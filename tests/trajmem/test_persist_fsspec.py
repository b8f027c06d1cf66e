"""The zarr container on fsspec file systems (memory://, file://): same schema, same checks."""

import fsspec
import numpy as np
import pytest

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConfigError, StorageError
from trajmem.storage import CorruptedFileError, ForeignFileError


@pytest.fixture(scope="module")
def mem(synth_set):
    return trajmem.TrajectoryMemory.build(
        synth_set.future[:400], FourierEncoder(), metadata={"log": np.repeat(["a", "b"], 200)}, progress=False
    )


def _urls(tmp_path, name):
    return [f"memory://trajmem-tests/{tmp_path.name}/{name}.zarr", f"file://{tmp_path}/{name}.zarr"]


def _chunk(url, array="keys"):
    fs, root = fsspec.core.url_to_fs(url)
    cur = trajmem.storage.fsspec_store._pointer(fs, root.rstrip("/"), url)["current"]
    return fs, sorted(p for p in fs.find(root) if f"/{cur}/{array}/c/" in p)


def test_round_trip_on_url_stores_and_versions_kept(mem, tmp_path):
    for url in _urls(tmp_path, "m"):
        for _ in range(3):  # save again: a new version each time, two are kept
            mem.save(url)
        back = trajmem.TrajectoryMemory.load(url)
        np.testing.assert_array_equal(back.keys, mem.keys)
        np.testing.assert_array_equal(back.ids, mem.ids)
        np.testing.assert_array_equal(back.trajectories, mem.trajectories)
        np.testing.assert_array_equal(back.metadata["log"], mem.metadata["log"])
        assert back.fingerprint == mem.fingerprint
        info = trajmem.TrajectoryMemory.inspect(url)
        assert info.n == 400 and info.bytes_on_disk > mem.keys.nbytes
        fs, root = fsspec.core.url_to_fs(url)
        names = sorted(p.rsplit("/", 1)[-1] for p in fs.ls(root, detail=False))
        # no lock on an object store: version names carry a random tag (vNNNNNN_<tag>)
        assert [n.split("_")[0] for n in names] == ["v000002", "v000003", "zarr.json"]
    # a store written through fsspec on a disk is an ordinary zarr memory for a local path
    local = trajmem.TrajectoryMemory.load(tmp_path / "m.zarr")
    np.testing.assert_array_equal(local.keys, mem.keys)


def test_corrupted_and_missing_chunks_and_foreign_stores_are_named(mem, tmp_path):
    for url in _urls(tmp_path, "bad"):
        mem.save(url)
        fs, chunks = _chunk(url)
        raw = bytearray(fs.cat_file(chunks[0]))
        raw[len(raw) // 2] ^= 0xFF
        fs.pipe_file(chunks[0], bytes(raw))
        with pytest.raises(CorruptedFileError, match="'keys' cannot be read"):
            trajmem.TrajectoryMemory.load(url)
        fs.rm(chunks[0])
        with pytest.raises(CorruptedFileError, match=r"'keys' is missing chunk\(s\) \[0\]"):
            trajmem.TrajectoryMemory.load(url)
        mem.save(url)  # a damaged memory may be replaced by a good one
        assert len(trajmem.TrajectoryMemory.load(url)) == 400
        fs, root = fsspec.core.url_to_fs(url)
        fs.pipe_file(root.rstrip("/") + "/zarr.json", b'{"zarr_format": 3, "node_type": "group"}')
        with pytest.raises(ForeignFileError, match="not a trajmem memory"):
            trajmem.TrajectoryMemory.load(url)
        with pytest.raises(ForeignFileError, match="refusing to overwrite"):
            mem.save(url)
    with pytest.raises(StorageError, match="does not exist"):
        trajmem.TrajectoryMemory.load("memory://trajmem-tests/nowhere/m.zarr")
    with pytest.raises(ConfigError, match="zarr store"):
        mem.save("memory://trajmem-tests/m.h5")
    with pytest.raises(ConfigError, match="memory-mapped"):
        trajmem.TrajectoryMemory.load(_urls(tmp_path, "m2")[0], mmap=True)


def test_a_pointer_moved_by_another_writer_during_a_save_is_refused(mem, tmp_path, monkeypatch):
    """No lock exists on an object store: a save that finds the pointer changed since it began
    refuses to move it (the other writer's memory stays), instead of overwriting it."""
    from trajmem.errors import ConcurrentWriteError
    from trajmem.storage import zarr_store

    other = trajmem.TrajectoryMemory.build(mem.trajectories[:50], FourierEncoder(), progress=False)
    for url in _urls(tmp_path, "race"):
        mem.save(url)
        real, fired = zarr_store.write_rows, []

        def racing(*a, fired=fired, real=real, url=url, **k):  # the other writer saves meanwhile
            if not fired:
                fired.append(True)
                monkeypatch.setattr(zarr_store, "write_rows", real)
                other.save(url)
                monkeypatch.setattr(zarr_store, "write_rows", racing)
            return real(*a, **k)

        monkeypatch.setattr(zarr_store, "write_rows", racing)
        with pytest.raises(ConcurrentWriteError, match="another writer"):
            mem.save(url)
        monkeypatch.setattr(zarr_store, "write_rows", real)
        back = trajmem.TrajectoryMemory.load(url)
        np.testing.assert_array_equal(back.keys, other.keys)  # the other writer's save survives
        fs, root = fsspec.core.url_to_fs(url)
        assert len([p for p in fs.ls(root, detail=False) if p.rsplit("/", 1)[-1].startswith("v")]) == 2
