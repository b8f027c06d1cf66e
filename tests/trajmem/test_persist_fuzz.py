"""Every byte corruption or truncation of a saved memory either raises a TrajmemError or leaves
every search result bit-identical (hypothesis chooses what to damage)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import trajmem
from trajmem.encoders import FourierEncoder
from trajmem.errors import TrajmemError

ENC = FourierEncoder(n_bands=4)
S = trajmem.synth.generate(300, seed=42)
QUERY = trajmem.Query(ENC.encode(trajmem.synth.generate(6, seed=8).future), ENC.fingerprint)


@pytest.fixture(scope="module")
def templates(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    mem = trajmem.TrajectoryMemory.build(S.future, ENC, metadata={"log": S.log}, progress=False)
    out = {}
    for ext in ("h5", "zarr"):
        p = root / f"m.{ext}"
        mem.save(p)
        if ext == "zarr":  # a second version: the store then holds an old one too
            m = trajmem.TrajectoryMemory.load(p)
            m.add(S.future[:40] + 0.5, ENC, metadata={"log": S.log[:40]}, progress=False)
            m.save(p)
            mem_z = m
        out[ext] = p
    ref = {"h5": mem.search(QUERY, 30), "zarr": mem_z.search(QUERY, 30)}
    return out, ref


def files_of(path: Path) -> list[Path]:
    return [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())


def damage(path: Path, data) -> str:
    files = files_of(path)
    target = files[data.draw(st.integers(0, len(files) - 1), label="file")]
    size = target.stat().st_size
    if size == 0:
        return "empty file"
    region = data.draw(st.sampled_from(["start", "anywhere", "end"]), label="region")
    if region == "start":
        off = data.draw(st.integers(0, min(size, 4096) - 1), label="offset")
    elif region == "end":
        off = data.draw(st.integers(max(0, size - 4096), size - 1), label="offset")
    else:
        off = data.draw(st.integers(0, size - 1), label="offset")
    op = data.draw(st.sampled_from(["flip", "overwrite", "truncate"]), label="op")
    if op == "truncate":
        with open(target, "r+b") as fh:
            fh.truncate(off)
        return f"truncate {target.name} at {off}"
    length = data.draw(st.integers(1, 64), label="length")
    with open(target, "r+b") as fh:
        fh.seek(off)
        old = fh.read(length)
        if op == "flip":
            new = bytes(b ^ (1 << data.draw(st.integers(0, 7), label="bit")) for b in old)
        else:
            new = data.draw(st.binary(min_size=len(old), max_size=len(old)), label="bytes")
        fh.seek(off)
        fh.write(new)
    return f"{op} {target.name}[{off}:{off + length}]"


@pytest.mark.parametrize("ext", ["h5", "zarr"])
@settings(max_examples=120)
@given(data=st.data())
def test_damage_raises_or_changes_nothing(templates, tmp_path_factory, ext, data):
    paths, ref = templates
    work = tmp_path_factory.mktemp("case") / f"m.{ext}"
    if ext == "zarr":
        shutil.copytree(paths[ext], work)
    else:
        shutil.copy(paths[ext], work)
    what = damage(work, data)
    try:
        mem = trajmem.TrajectoryMemory.load(work)
        res = mem.search(QUERY, 30)
    except TrajmemError:
        return
    r = ref[ext]
    assert np.array_equal(res.ids, r.ids), what
    assert np.array_equal(res.scores, r.scores), what
    assert np.array_equal(res.trajectories, r.trajectories), what
    assert np.array_equal(res.metadata["log"], r.metadata["log"]), what
