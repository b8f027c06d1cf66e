"""Files of format version 1, written by trajmem 0.1.0 and kept as they were
(``tests/data/v1``, made by its ``make.py``): they still load, verify and search bit-identically,
in both containers, with their saved reduced index."""

import shutil
from pathlib import Path

import numpy as np
import pytest

import trajmem

V1 = Path(__file__).resolve().parents[1] / "data" / "v1"


@pytest.fixture()
def frozen(tmp_path):
    """A copy (loading never writes, but a test must not be able to touch the frozen files)."""
    for p in V1.iterdir():
        (shutil.copytree if p.is_dir() else shutil.copy2)(p, tmp_path / p.name)
    with np.load(tmp_path / "expected.npz") as z:
        expected = dict(z)
    return tmp_path, expected, (tmp_path / "fingerprint.txt").read_text().strip()


@pytest.mark.parametrize("name", ["memory.h5", "memory.zarr"])
def test_version_1_files_load_and_search_bit_identically(frozen, name):
    root, want, fp = frozen
    info = trajmem.TrajectoryMemory.inspect(root / name)
    assert info.format_version == 1 and info.n == 240 and info.fingerprint == fp
    mem = trajmem.TrajectoryMemory.load(root / name)
    assert mem.metadata.keys() == {"log", "scenario", "t"}
    assert mem.ids[0] == 7 and mem.ids[-1] == 7 + 3 * 239
    res = mem.search(trajmem.Query(want["latents"], fp), 20)
    np.testing.assert_array_equal(res.ids, want["ids"])
    np.testing.assert_array_equal(res.scores, want["scores"])
    # the encoder rebuilt from the stored configuration is the one that made the keys
    enc = trajmem.encoders.from_config(mem.encoder_config)
    assert enc.fingerprint == fp


def test_the_version_1_index_sidecar_is_loaded_not_rebuilt(frozen, monkeypatch):
    root, want, fp = frozen
    mem = trajmem.TrajectoryMemory.load(root / "memory.h5")

    def no_build(*a, **k):
        raise AssertionError("the saved version-1 index must be loaded, not rebuilt")

    monkeypatch.setattr(trajmem.index.registry, "build_index", no_build)
    mem.add_index("reduced", dim=12, alpha=4.0)
    res = mem.search(trajmem.Query(want["latents"], fp), 20, index="reduced")
    np.testing.assert_array_equal(res.ids, want["reduced_ids"])
    np.testing.assert_array_equal(res.scores, want["reduced_scores"])
