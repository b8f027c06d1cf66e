"""Saving protects without locking the user out, and a load checks what a header says: a
backup copy saved elsewhere never blocks the original path, an h5py handle open in the same
process neither, a file system without flock gets a lock that works, a stale n_rows is repaired
by the next save, and a header forged to claim another encoder is refused."""

from __future__ import annotations

import errno
import fcntl
from dataclasses import replace

import h5py
import numpy as np
import pytest

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import ConcurrentWriteError, StorageError
from trajmem.storage import CorruptedFileError, hdf5

ENC = FourierEncoder(n_bands=4)


def _mem(n: int, seed: int) -> trajmem.TrajectoryMemory:
    s = trajmem.synth.generate(n, seed=seed)
    return trajmem.TrajectoryMemory.build(s.future, ENC, metadata={"log": s.log}, progress=False)


def _add(mem: trajmem.TrajectoryMemory, n: int, seed: int) -> None:
    s = trajmem.synth.generate(n, seed=seed)
    mem.add(s.future, ENC, metadata={"log": s.log}, progress=False)


@pytest.mark.parametrize("backup", ["backup.zarr", "backup.h5"])
def test_a_backup_copy_never_locks_the_original_path_and_a_second_writer_is_still_refused(tmp_path, backup):
    main = tmp_path / "main.h5"
    _mem(300, 11).save(main)
    mem = trajmem.TrajectoryMemory.load(main)
    _add(mem, 20, 12)
    mem.save(tmp_path / backup)  # a copy elsewhere
    mem.save(main)  # the original path: an ordinary append, not "holds another memory"
    assert (
        len(trajmem.TrajectoryMemory.load(main))
        == len(trajmem.TrajectoryMemory.load(tmp_path / backup))
        == 320
    )
    _add(mem, 5, 13)
    mem.save(tmp_path / backup)  # and the copy goes on too
    other = trajmem.TrajectoryMemory.load(main)  # a real second writer moves main on
    _add(other, 7, 14)
    other.save(main)
    _add(mem, 1, 15)
    with pytest.raises(ConcurrentWriteError, match="changed since this memory was loaded"):
        mem.save(main)
    assert len(trajmem.TrajectoryMemory.load(main)) == 327  # nothing lost


def test_a_memory_loads_and_saves_while_an_h5py_handle_is_open(tmp_path):
    path = tmp_path / "m.h5"
    mem = _mem(200, 11)
    mem.save(path)
    with h5py.File(path, "r") as f:  # h5py's default locking
        again = trajmem.TrajectoryMemory.load(path)
        _add(again, 10, 12)
        again.save(path)
        assert f["keys"].shape[1] == mem.dim
    assert len(trajmem.TrajectoryMemory.load(path)) == 210


def test_without_flock_a_stale_lock_file_does_not_block_a_save(tmp_path, monkeypatch):
    path = tmp_path / "m.h5"
    _mem(100, 11).save(path)  # leaves the empty .m.h5.lock behind, as every save does
    assert (tmp_path / ".m.h5.lock").exists()

    def no_flock(*_a, **_k):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    monkeypatch.setenv("TRAJMEM_LOCK_TIMEOUT", "5")
    mem = trajmem.TrajectoryMemory.load(path)
    _add(mem, 10, 12)
    mem.save(path)  # a POSIX record lock instead of filelock's soft lock: no wait, no failure
    assert len(trajmem.TrajectoryMemory.load(path)) == 110
    monkeypatch.setattr(fcntl, "lockf", no_flock)  # neither kind of lock: said at once, by name
    _add(mem, 1, 13)
    with pytest.raises(
        StorageError, match=r"file system \(.*\) supports neither flock nor POSIX record locks"
    ):
        mem.save(path)


def test_a_stale_n_rows_is_repaired_by_the_next_save(tmp_path, monkeypatch):
    path = tmp_path / "m.h5"
    _mem(100, 11).save(path)
    mem = trajmem.TrajectoryMemory.load(path)
    _add(mem, 10, 12)
    with monkeypatch.context() as m:  # killed between the header commit and the n_rows write
        m.setattr(hdf5, "_update_n_rows", lambda *a, **k: None)
        m.setattr(hdf5, "n_rows_current", lambda *a, **k: True)
        mem.save(path)
    with h5py.File(path, "r") as f:
        assert int(f.attrs["n_rows"]) == 100  # stale: 110 rows are committed
    assert len(trajmem.TrajectoryMemory.load(path)) == 110
    trajmem.TrajectoryMemory.load(path).save(path)  # the next save, nothing new: repaired
    with h5py.File(path, "r") as f:
        assert int(f.attrs["n_rows"]) == 110 and int(f["keys"].attrs["n_rows"]) == 110
    with h5py.File(path, "r+") as f:  # an h5py user re-assigns it
        f.attrs["n_rows"] = 3
    mem = trajmem.TrajectoryMemory.load(path)
    _add(mem, 5, 13)
    mem.save(path)
    with h5py.File(path, "r") as f:
        assert int(f.attrs["n_rows"]) == 115
    back = trajmem.TrajectoryMemory.load(path)
    np.testing.assert_array_equal(back.keys, mem.keys)


def test_a_header_forged_to_claim_another_encoder_is_refused(tmp_path):
    path = tmp_path / "m.h5"
    _mem(300, 11).save(path)
    header, f = hdf5.read_header(path)
    f.close()
    other = FourierEncoder(n_bands=4, scale=1 / 32)  # same key width, other keys
    forged = replace(header, encoder_config=other.config(), fingerprint=other.fingerprint)
    with h5py.File(path, "r+") as f:
        packed = hdf5._pack(forged, f["header"].shape[1])
        f["header"][0] = packed
        f["header"][1] = packed
    assert trajmem.TrajectoryMemory.inspect(path).fingerprint == other.fingerprint  # consistent on its face
    with pytest.raises(CorruptedFileError, match="were not made by the encoder its header names"):
        trajmem.TrajectoryMemory.load(path)
    half = replace(header, fingerprint=other.fingerprint)  # config and fingerprint disagree
    with h5py.File(path, "r+") as f:
        packed = hdf5._pack(half, f["header"].shape[1])
        f["header"][0] = packed
        f["header"][1] = packed
    with pytest.raises(CorruptedFileError):
        trajmem.TrajectoryMemory.load(path)
