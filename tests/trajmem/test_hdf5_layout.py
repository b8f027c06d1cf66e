"""An HDF5 memory read by a plain h5py user: the rows in use as an attribute beside the reserved
room (kept true by in-place appends), strings as HDF5 UTF-8 strings; older files still load."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

import trajmem
from trajmem.encoders import FourierEncoder

ENC = FourierEncoder()
V1 = Path(__file__).resolve().parents[1] / "data" / "v1"


def _rows(path: Path) -> dict[str, int]:
    with h5py.File(path, "r") as f:
        out = {"/": int(f.attrs["n_rows"])}
        f.visititems(lambda k, v: out.__setitem__(k, int(v.attrs["n_rows"])) if "n_rows" in v.attrs else None)
        return out


def _memory(n: int, seed: int, word: str = "log") -> trajmem.TrajectoryMemory:
    s = trajmem.synth.generate(n, seed=seed)
    meta = {"log": np.array([f"{word}-é{i % 5}" for i in range(n)]), "t": np.arange(n, dtype=float)}
    return trajmem.TrajectoryMemory.build(s.future, ENC, metadata=meta, progress=False)


@given(st.lists(st.integers(1, 40), min_size=1, max_size=4), st.booleans())
def test_n_rows_follows_every_save_and_append(tmp_path_factory, appends, long_name):
    path = tmp_path_factory.mktemp("h5") / "m.h5"
    mem = _memory(50, 1)
    mem.save(path)
    n = 50
    for i, extra in enumerate(appends):
        grow = _memory(extra, 10 + i, word="a-much-longer-log-name" if long_name and i == 1 else "log")
        mem = trajmem.TrajectoryMemory.load(path)
        mem.add(np.asarray(grow.trajectories), ENC, metadata={k: grow.metadata[k] for k in ("log", "t")},
                progress=False)  # fmt: skip
        mem.save(path)
        n += extra
        rows = _rows(path)
        assert set(rows.values()) == {n}, rows
        with h5py.File(path, "r") as f:
            assert f["keys"].shape[0] >= n  # the rest is room reserved for appends
            assert h5py.check_string_dtype(f["meta/log"].dtype).encoding == "utf-8"
            logs = f["meta/log"].asstr()[:n]
        np.testing.assert_array_equal(logs, trajmem.TrajectoryMemory.load(path).metadata["log"])


def test_an_h5py_user_reads_the_rows_in_use(tmp_path):
    path = tmp_path / "m.h5"
    _memory(30, 2).save(path)
    with h5py.File(path, "r") as f:
        n = f.attrs["n_rows"]
        traj = f["trajectories"][:n]
        logs = f["meta/log"].asstr()[:n]
    mem = trajmem.TrajectoryMemory.load(path)
    np.testing.assert_array_equal(traj, mem.trajectories)
    assert logs[:2].tolist() == ["log-é0", "log-é1"]


def test_a_code_point_file_of_format_1_still_loads_and_saves_as_strings(tmp_path):
    old = tmp_path / "old.h5"
    shutil.copy(V1 / "memory.h5", old)
    with h5py.File(old, "r") as f:
        assert "n_rows" not in f.attrs  # written before the attribute existed
    mem = trajmem.TrajectoryMemory.load(old)
    cols = {k: v for k, v in mem.metadata.items() if v.dtype.kind == "U"}
    assert cols  # the frozen file has string columns, stored as code points
    mem.save(tmp_path / "new.h5")
    again = trajmem.TrajectoryMemory.load(tmp_path / "new.h5")
    for k, v in cols.items():
        np.testing.assert_array_equal(again.metadata[k], v)
    assert set(_rows(tmp_path / "new.h5").values()) == {len(mem)}
