"""A sharded memory on a local Dask cluster: build it from a zarr array of trajectories, search
it, and get exactly the single memory's answer.

Needs: trajmem[dask] (dask.distributed, zarr, fsspec).

    python examples/sharded_dask.py [WORKERS]
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

import trajmem
import trajmem.util

trajmem.util.exit_without("examples/sharded_dask.py", "dask")

import zarr  # noqa: E402 - after the check: a missing extra is one line, not a traceback
from distributed import Client, LocalCluster  # noqa: E402

if __name__ == "__main__":  # Dask's worker processes import this file
    workers = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    root = Path(tempfile.mkdtemp())
    s = trajmem.synth.generate(20_000, seed=42)
    src = root / "trajectories.zarr"  # the chunked array the workers read
    zarr.create_array(src, shape=s.future.shape, dtype="float32", chunks=(5_000, 8, 3))[:] = s.future
    enc = trajmem.encoders.FourierEncoder()
    q = trajmem.OracleProducer(enc).produce(trajmem.synth.generate(32, seed=7))
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=None, silence_logs=40)
    with cluster, Client(cluster) as client:
        report = trajmem.build_sharded(src, enc, root / "memory.shards",
                                       shard_rows=5_000, client=client)  # fmt: skip
        print(f"{report.shards} shards, {report.rows:,} rows ({report.built} built)")
        sharded = trajmem.ShardedMemory.open(root / "memory.shards", client=client)
        res = sharded.search(q, 50)
    single = trajmem.TrajectoryMemory.build(s.future, enc, progress=False).search(q, 50)
    assert np.array_equal(res.ids, single.ids) and np.array_equal(res.scores, single.scores)
    print("sharded top-50 == single memory's, ids and scores")
