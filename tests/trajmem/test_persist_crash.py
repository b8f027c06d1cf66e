"""Crash safety: a writer killed (SIGKILL) at random instants never leaves a memory that
neither loads as the old version nor as the new one."""

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import trajmem

REPO = Path(__file__).resolve().parents[2]

WRITER = textwrap.dedent(
    """
    import sys, numpy as np, trajmem
    path = sys.argv[1]
    enc = trajmem.encoders.FourierEncoder(n_bands=4)
    a = trajmem.synth.generate(3000, seed=1)
    b = trajmem.synth.generate(3500, seed=2)
    extra = trajmem.synth.generate(100, seed=3)
    A = trajmem.TrajectoryMemory.build(a.future, enc, metadata={"log": a.log}, progress=False)
    B = trajmem.TrajectoryMemory.build(b.future, enc, metadata={"log": b.log}, progress=False)
    print("ready", flush=True)
    while True:
        A.save(path, overwrite=True)                   # full rewrite (3000 rows)
        m = trajmem.TrajectoryMemory.load(path)
        m.add(extra.future, enc, metadata={"log": extra.log}, progress=False)
        m.save(path)                                   # append in place (3100 rows)
        B.save(path, overwrite=True)                   # full rewrite (3500 rows)
    """
)


def expected_memories():
    enc = trajmem.encoders.FourierEncoder(n_bands=4)
    a, b = trajmem.synth.generate(3000, seed=1), trajmem.synth.generate(3500, seed=2)
    extra = trajmem.synth.generate(100, seed=3)
    A = trajmem.TrajectoryMemory.build(a.future, enc, metadata={"log": a.log}, progress=False)
    B = trajmem.TrajectoryMemory.build(b.future, enc, metadata={"log": b.log}, progress=False)
    A2 = trajmem.TrajectoryMemory.build(
        np.concatenate([a.future, extra.future]),
        enc,
        metadata={"log": np.concatenate([a.log, extra.log])},
        progress=False,
    )
    q = trajmem.Query(enc.encode(trajmem.synth.generate(5, seed=9).future), enc.fingerprint)
    return {3000: A, 3100: A2, 3500: B}, q


@pytest.mark.parametrize("ext", ["h5", "zarr"])
def test_killed_writer_leaves_old_or_new(tmp_path, ext):
    mems, q = expected_memories()
    refs = {n: m.search(q, 20) for n, m in mems.items()}
    path = tmp_path / f"m.{ext}"
    mems[3500].save(path)  # the memory the user had before
    rng = random.Random(42)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    seen = set()
    kills = 0
    # 12 kills within 0.5 s of the start; on a slow moment of the machine the writer may not
    # get past one stage that soon, so up to 12 more, later, until two stages have been seen
    while kills < 12 or (len(seen) < 2 and kills < 24):
        late = kills >= 12
        kills += 1
        child = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, env=env)
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(rng.uniform(0.0, 2.0 if late else 0.5))
        child.send_signal(signal.SIGKILL)
        child.wait()
        mem = trajmem.TrajectoryMemory.load(path, verify=True)
        assert len(mem) in refs, len(mem)
        res = mem.search(q, 20)
        np.testing.assert_array_equal(res.ids, refs[len(mem)].ids)
        np.testing.assert_array_equal(res.scores, refs[len(mem)].scores)
        seen.add(len(mem))
    assert len(seen) >= 2  # the kills really landed at different stages
