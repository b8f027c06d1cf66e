"""Type-checked, never run: every name ``trajmem`` exports, used as a user would, under
``mypy --strict`` (.ci/run). A public function without annotations, or one returning ``Any``
where a type is documented, fails here."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import trajmem
from trajmem.index import Index, Shortlists
from trajmem.storage import Info


def use(tmp: Path) -> None:
    s: trajmem.synth.SynthSet = trajmem.synth.generate(100, seed=42)
    enc = trajmem.encoders.FourierEncoder()
    mem: trajmem.TrajectoryMemory = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    other = trajmem.TrajectoryMemory.from_keys(mem.keys, mem.trajectories, fingerprint=mem.fingerprint)
    producers: list[trajmem.QueryProducer] = [
        trajmem.OracleProducer(enc),
        trajmem.ConstantVelocityProducer(enc),
        trajmem.ConstantTurnRateProducer(enc),
        trajmem.MedoidProducer(mem),
        trajmem.RandomProducer(mem),
    ]
    q: trajmem.Query = producers[0].produce(s)
    res: trajmem.SearchResult = mem.search(q, 10, exclude={"ids": mem.ids[:2]})
    one: trajmem.Candidates = res[0]
    keys: np.ndarray = mem.query_keys(q)
    knn: trajmem.KnnResult = trajmem.knn(keys, other.keys, 5)
    ids: np.ndarray = knn.ids
    idx: Index = mem.add_index("reduced", dim=8, directory=False)
    mem.search(q, 10, index="reduced", params=trajmem.SearchParams(alpha=2.0))
    mem.search(q, 10, params=None)
    _ivf = trajmem.IVFParams(nprobe=4)
    _hnsw = trajmem.HNSWParams(ef_search=64)
    short: Shortlists = idx.shortlists(keys, 10)
    padded: trajmem.PaddedResult = mem.search_available(keys, 10)
    sel: trajmem.Selection = trajmem.select(res, scores=res.scores, failure_probability=None, tau=0.2)
    mem.save(tmp / "m.h5")
    info: Info = trajmem.TrajectoryMemory.inspect(tmp / "m.h5")
    back: trajmem.TrajectoryMemory = trajmem.TrajectoryMemory.load(tmp / "m.h5")
    n: int = len(back) + info.n + len(sel) + len(one) + len(short) + int(padded.counts.sum()) + len(ids)
    sharded: trajmem.ShardedMemory = trajmem.ShardedMemory.open(tmp / "shards")
    _report = trajmem.build_sharded(tmp / "src.zarr", enc, tmp / "shards", shard_rows=50)
    res2: trajmem.SearchResult = sharded.search(q, 5)
    _memories: list[trajmem.MemoryLike] = [mem, sharded]  # one contract for both
    err: type[trajmem.TrajmemError] = trajmem.TrajmemError
    gate: trajmem.Gate | None = None
    reranker: trajmem.Reranker | None = None
    folder: Path = mem.save_index("reduced")
    w: trajmem.data.Windows = trajmem.data.load_windows(tmp / "w.npz")
    recs: list[trajmem.data.Recording] = list(trajmem.data.read_scenarionet(tmp / "db", progress=False))
    sn: trajmem.data.Windows = trajmem.data.from_scenarionet(tmp / "db", tracks="vehicles")
    rec: trajmem.data.Recording = trajmem.data.read_av2_scenario(tmp / "s.parquet")
    av: trajmem.data.Windows = trajmem.data.from_av2_scenario(tmp / "s.parquet", tracks="ego")
    both: trajmem.data.Windows = trajmem.data.concat_windows(
        [w, sn, av, rec.windows(), *(r.windows() for r in recs)]
    )
    cols: dict[str, np.ndarray] = both.metadata()
    print(n, res2.k, err, gate, reranker, trajmem.__version__, folder, cols, sharded.metadata_columns)
