"""How the frozen format-version-1 files beside this script were made (trajmem 0.1.0).

They are kept as written, like voyager's ``tests/indices/v1``: a later trajmem must load and
search them bit-identically (``tests/trajmem/test_frozen_v1.py``). Do not regenerate them unless
the format version changes; then add a ``v2`` folder and keep this one.

    python tests/data/v1/make.py
"""

from pathlib import Path

import numpy as np

import trajmem

HERE = Path(__file__).resolve().parent


def main() -> None:
    s = trajmem.synth.generate(240, seed=42)
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(
        s.future,
        enc,
        ids=np.arange(240, dtype=np.int64) * 3 + 7,
        metadata={"log": s.log, "scenario": s.scenario, "t": np.linspace(0.0, 1.0, 240)},
        progress=False,
    )
    mem.save(HERE / "memory.h5", reserve=0, overwrite=True)  # no room for appends: a small file
    mem.save(HERE / "memory.zarr", overwrite=True)
    again = trajmem.TrajectoryMemory.load(HERE / "memory.h5")
    again.add_index("reduced", dim=12, alpha=4.0, directory=True)  # saved in memory.h5.indexes/
    held = trajmem.synth.generate(6, seed=7)
    q = trajmem.producers.ConstantVelocityProducer(enc).produce(held)
    exact = mem.search(q, 20)
    red = again.search(q, 20, index="reduced")
    np.savez(
        HERE / "expected.npz",
        latents=q.latents,
        ids=exact.ids,
        scores=exact.scores,
        reduced_ids=red.ids,
        reduced_scores=red.scores,
    )
    (HERE / "fingerprint.txt").write_text(enc.fingerprint + "\n")
    for lock in HERE.rglob(".*.lock"):  # the writers' lock files are not part of the format
        lock.unlink()


if __name__ == "__main__":
    main()
