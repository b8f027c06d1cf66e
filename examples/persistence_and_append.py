"""Save a memory, load it back (keys memory-mapped, checksums verified), append rows in place,
and see a second writer refused instead of losing the first one's rows.

Needs: the core install only.

    python examples/persistence_and_append.py [DIRECTORY]
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

import trajmem
from trajmem.errors import ConcurrentWriteError

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp())
enc = trajmem.encoders.FourierEncoder()
s = trajmem.synth.generate(5_000, seed=42)
mem = trajmem.TrajectoryMemory.build(s.future, enc, metadata={"log": s.log}, progress=False)
mem.save(out / "memory.h5")
print(trajmem.TrajectoryMemory.inspect(out / "memory.h5").as_dict()["n"], "rows saved")

a = trajmem.TrajectoryMemory.load(out / "memory.h5")  # two writers load the same version
b = trajmem.TrajectoryMemory.load(out / "memory.h5")
more = trajmem.synth.generate(100, seed=1)
a.add(more.future, enc, metadata={"log": more.log}, progress=False)
a.save(out / "memory.h5")  # appended in place: the existing keys are not rewritten
b.add(more.future[:10], enc, metadata={"log": more.log[:10]}, progress=False)
try:
    b.save(out / "memory.h5")
except ConcurrentWriteError as exc:  # b would erase a's rows: refused
    print("second writer refused:", str(exc).split(";")[0])

again = trajmem.TrajectoryMemory.load(out / "memory.h5")
assert len(again) == 5_100 and np.array_equal(again.keys, a.keys)
q = trajmem.OracleProducer(enc).produce(more)
assert np.array_equal(again.search(q, 5).ids, a.search(q, 5).ids)
print(len(again), "rows after the append; zarr works the same:", end=" ")
again.save(out / "memory.zarr")
print(len(trajmem.TrajectoryMemory.load(out / "memory.zarr")))
