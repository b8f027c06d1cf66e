"""The finiteness check of every entry point works in row chunks: the first bad element is
named exactly, wherever the chunks fall, and a memory-mapped matrix is never shadowed by a mask
of its size."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

import trajmem
from trajmem import _validate
from trajmem.errors import NonFiniteError


@pytest.mark.parametrize("chunk", [1, 7, 64, 1 << 22])
def test_the_first_bad_element_is_named_whatever_the_chunks(monkeypatch, chunk):
    monkeypatch.setattr(_validate, "FINITE_CHUNK_ELEMENTS", chunk)
    x = np.zeros((50, 6), np.float32)
    x[33, 4], x[40, 1] = np.inf, np.nan
    with pytest.raises(NonFiniteError, match=r"the first is inf at index \(33, 4\)"):
        _validate.check_finite(x, "keys")
    with pytest.raises(NonFiniteError, match=r"index \(\)"):
        _validate.check_finite(np.array(np.nan), "a scalar")
    _validate.check_finite(np.zeros((0, 3)), "empty")


def test_knn_over_a_memory_mapped_matrix_checks_it_in_small_pieces(tmp_path):
    path = tmp_path / "keys.npy"
    keys = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(100_000, 256))
    keys[:] = 1 / 16.0  # unit rows
    keys.flush()
    del keys
    mapped = np.load(path, mmap_mode="r")
    tracemalloc.start()
    try:
        _validate.check_finite(mapped, "keys")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16e6  # a full mask would be 25.6 MB
    res = trajmem.knn(np.asarray(mapped[:2]), mapped, 3)
    assert res.ids.shape == (2, 3)


def test_search_available_refuses_keys_that_are_not_finite_unit_rows():
    """``search_available`` takes keys as ``query_keys`` makes them: a NaN or a row that is not
    unit would rank by something that is not a cosine (silently), so both are refused by row."""
    mem = trajmem.TrajectoryMemory.build(
        trajmem.synth.trajectories(64, seed=42), trajmem.encoders.FourierEncoder()
    )
    keys = mem.query_keys(mem.keys[:3].reshape(3, -1), fingerprint=mem.fingerprint)
    got = mem.search_available(keys, 5)
    np.testing.assert_array_equal(got.ids, mem.search(keys, 5, fingerprint=mem.fingerprint).ids)
    bad = keys.copy()
    bad[1, 2] = np.nan
    with pytest.raises(NonFiniteError, match=r"keys"):
        mem.search_available(bad, 5)
    with pytest.raises(trajmem.errors.ShapeError, match=r"unit rows.*row 2 has norm 2"):
        mem.search_available(np.concatenate([keys[:2], 2 * keys[2:]]), 5)
