import numpy as np
import pytest

from tests.conftest import WINDOWS, require
from trajmem.data import load_windows, split_by_log
from trajmem.errors import ConfigError, DataFileError


def test_load_windows_follows_design(windows):
    w = windows
    raw = np.load(require(WINDOWS), allow_pickle=False)
    n = len(raw["future"])
    assert len(w) == n == 4924
    assert w.future.shape == (n, 8, 3) and w.history.shape == (n, 4, 3)
    np.testing.assert_array_equal(w.history[:, :3], raw["past"][:, 1:])  # t-1.5, t-1.0, t-0.5
    np.testing.assert_array_equal(w.history[:, 3], 0.0)  # t: the origin
    assert set(w.source) == {"kitti", "comma2k19", "l5kit", "av2"}
    assert w.log_keys[0] == "kitti/00"


def test_split_by_log_keeps_logs_apart(windows):
    w = windows
    train, test = split_by_log(w.log_keys, groups=w.source)
    assert len(train) + len(test) == len(w)
    assert not set(w.log_keys[train]) & set(w.log_keys[test])
    # every source with two or more logs gives at least one to test; single-log ones stay in train
    assert {"kitti", "av2"} <= set(w.source[test])
    assert {"comma2k19", "l5kit"}.isdisjoint(set(w.source[test]))
    again = split_by_log(w.log_keys, groups=w.source)
    np.testing.assert_array_equal(again[1], test)


def test_split_bad_input():
    with pytest.raises(ConfigError, match="test_fraction"):
        split_by_log(np.array(["a", "b"]), test_fraction=1.5)


def test_missing_and_foreign_files(tmp_path):
    with pytest.raises(DataFileError, match="does not exist"):
        load_windows(tmp_path / "nope.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(DataFileError, match="missing"):
        load_windows(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(DataFileError, match="cannot read"):
        load_windows(tmp_path / "junk.npz")


def test_headings_are_unwrapped(tmp_path):
    n = 2
    fut = np.zeros((n, 8, 3), np.float32)
    fut[..., 2] = np.linspace(0.5, 3.9, 8)  # a U-turn to the left ...
    fut[..., 2] = np.angle(np.exp(1j * fut[..., 2]))  # ... stored wrapped, as in the data files
    past = np.zeros((n, 4, 3), np.float32)
    np.savez(
        tmp_path / "w.npz",
        past=past,
        future=fut,
        speed=np.ones(n, np.float32),
        source=np.array(["s", "s"]),
        log=np.array(["a", "b"]),
        t=np.zeros(n),
    )
    w = load_windows(tmp_path / "w.npz")
    np.testing.assert_allclose(w.future[0, :, 2], np.linspace(0.5, 3.9, 8), atol=1e-5)
