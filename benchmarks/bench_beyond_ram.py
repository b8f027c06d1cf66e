"""Memories larger than RAM: each path in its own process under a memory limit, side by side
with the numpy memory-map brute force and FAISS.

    python benchmarks/bench_beyond_ram.py                          # 1,000,000 x 2,048 under 3 GB
    python benchmarks/bench_beyond_ram.py --rows 400000 --limit-gb 1.2   # the same ratio, smaller

The keys (structured: a smooth function of 16 numbers, as trajectory keys are) are written once
to ``--dir`` as a ``.npy`` in chunks. Every step then runs in a fresh process placed in a memory
cgroup of ``--limit-gb`` (cgroup v2 ``memory.max`` or v1 ``memory.limit_in_bytes``, whichever
this machine mounts writable; without either the steps run unlimited and the table says so), the
files' pages evicted first (``posix_fadvise(DONTNEED)``: a cold start without root). Per step:
wall times, the peak anonymous memory (``RssAnon`` sampled every 5 ms: the memory a limit
kills for; file pages of a memory map are reclaimable) and the bytes read from disk
(``/proc/self/io``). A step killed by the limit is reported as such.

Steps: ``numpy`` (chunked matmul + running top-k over ``np.load(mmap_mode="r")``: the peer),
``faiss`` (``faiss.knn`` over the same map), ``trajmem-exact`` (``from_keys`` of the map, exact
search), ``save-h5`` (that memory saved to HDF5), ``load-h5`` (loaded memory-mapped, exact
search from disk), ``reduced`` (the reduced index on the loaded memory: cold batch-1 queries
with gathers through the random-access twin and, for comparison, through the scan map),
``save-zarr``/``load-zarr`` (the zarr container: keys streamed into a spill file),
``append-h5`` (50,000 rows appended to the loaded HDF5 memory and saved into its reserved room),
``sharded`` (2,016-d Fourier keys of the same trajectories in 20 HDF5 shards, built and searched
on 2 Dask workers of 1.2 GB inside the limit: the workers map the shards in place).
``--repeat N`` runs the read-only steps N times in turns (numpy, then each trajmem step, then
numpy again …): on a VM whose disk streams the same file at 3.2–5.9 s from one run to the next,
a single turn decides little. The table then shows each step's medians and, per step, the median
of its ratios to the numpy run of the same turn (paired). Writes
``benchmarks/results/bench_beyond_ram.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _common import median_time, print_table, write_json  # the script folder is on sys.path

K = 300
FP = "bench:beyond-ram"
SHARD_FORMAT = "h5"  # the sharded step's shards: mapped in place by the workers


# -- measurement inside a step ------------------------------------------------------------------
class Probe:
    """Peak ``RssAnon`` (sampled) and disk bytes read since it started."""

    def __init__(self) -> None:
        self.peak, self._stop = 0, threading.Event()
        self.read0 = self._read_bytes()
        threading.Thread(target=self._run, daemon=True).start()

    @staticmethod
    def _anon() -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) * 1024
        return 0

    @staticmethod
    def _read_bytes() -> int:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("read_bytes:"):
                return int(line.split()[1])
        return 0

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self._anon())

    def done(self) -> dict:
        self._stop.set()
        self.peak = max(self.peak, self._anon())
        return {"peak_anon_mb": self.peak / 1e6, "read_mb": (self._read_bytes() - self.read0) / 1e6}


def evict(*paths: Path) -> None:
    """Drop the page cache of ``paths`` (a cold start)."""
    for p in paths:
        for f in [p] if p.is_file() else [x for x in p.rglob("*") if x.is_file()]:
            fd = os.open(f, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def drop_mapped(mem, path: Path) -> None:
    """Make ``mem``'s memory-mapped keys cold: its maps (the scan map and the random-access
    twin) drop their pages (``MADV_DONTNEED``), then the file's page cache is evicted."""
    import mmap

    from trajmem.storage.random_access import random_access

    for a in (mem._store.keys, random_access(mem._store.keys)):
        m = getattr(a, "_mmap", None)
        while m is None and a is not None:
            a = getattr(a, "base", None)
            m = a if isinstance(a, mmap.mmap) else None
        if m is not None:
            m.madvise(mmap.MADV_DONTNEED)
    evict(path)


def timed(fn, repeat: int = 3) -> float:
    """Median of ``repeat`` timed calls after one untimed (:func:`_common.median_time`)."""
    return median_time(fn, repeat=repeat, warmup=1)


def numpy_topk(keys: np.ndarray, q: np.ndarray, k: int, chunk: int = 32768) -> np.ndarray:
    """The peer: chunked ``block @ q.T`` over a memory map with a running top-k."""
    best_s = np.full((len(q), 0), -np.inf, np.float32)
    best_i = np.empty((len(q), 0), np.int64)
    for s in range(0, len(keys), chunk):
        sc = q @ np.asarray(keys[s : s + chunk]).T
        cs = np.concatenate([best_s, sc], 1)
        ci = np.concatenate([best_i, np.broadcast_to(np.arange(s, s + sc.shape[1]), sc.shape)], 1)
        top = np.argpartition(-cs, k - 1, axis=1)[:, :k] if cs.shape[1] > k else np.argsort(-cs, 1)
        best_s, best_i = np.take_along_axis(cs, top, 1), np.take_along_axis(ci, top, 1)
    return best_i


def step(name: str, d: Path) -> dict:
    import trajmem

    keys_path, q_path, h5 = d / "keys.npy", d / "queries.npy", d / "memory.h5"
    qs = np.load(q_path)
    q1, q64 = qs[:1], qs[:64]
    out: dict = {}
    if name == "numpy":
        evict(keys_path)
        probe = Probe()
        keys = np.load(keys_path, mmap_mode="r")
        out["b1_s"] = timed(lambda: numpy_topk(keys, q1, K), 2)
        out["b64_s"] = timed(lambda: numpy_topk(keys, q64, K), 2)
        out |= probe.done()
    elif name == "faiss":
        import faiss

        evict(keys_path)
        probe = Probe()
        keys = np.load(keys_path, mmap_mode="r")
        out["b1_s"] = timed(lambda: faiss.knn(q1, keys, K, metric=faiss.METRIC_INNER_PRODUCT), 2)
        out["b64_s"] = timed(lambda: faiss.knn(q64, keys, K, metric=faiss.METRIC_INNER_PRODUCT), 2)
        out |= probe.done()
    elif name == "trajmem-exact":
        evict(keys_path)
        probe = Probe()
        keys = np.load(keys_path, mmap_mode="r")
        traj = np.load(d / "trajectories.npy", mmap_mode="r")
        t0 = time.perf_counter()
        mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint=FP)
        out["from_keys_s"] = time.perf_counter() - t0
        out["keys_on_disk"] = bool(np.shares_memory(mem._store.keys, keys))
        out["b1_s"] = timed(lambda: mem.search(trajmem.Query(q1, FP), K), 2)
        out["b64_s"] = timed(lambda: mem.search(trajmem.Query(q64, FP), K), 2)
        out |= probe.done()
    elif name in ("save-h5", "save-zarr"):  # the memory of the memory-mapped keys, saved
        evict(keys_path)
        probe = Probe()
        keys = np.load(keys_path, mmap_mode="r")
        mem = trajmem.TrajectoryMemory.from_keys(
            keys, np.load(d / "trajectories.npy", mmap_mode="r"), fingerprint=FP
        )
        t0 = time.perf_counter()
        mem.save(h5 if name == "save-h5" else d / "memory.zarr", overwrite=True)
        out["save_s"] = time.perf_counter() - t0
        out |= probe.done()
    elif name == "load-h5":
        evict(h5)
        probe = Probe()
        t0 = time.perf_counter()
        mem = trajmem.TrajectoryMemory.load(h5, mmap=True, verify=False)
        out["load_s"] = time.perf_counter() - t0
        out["b1_s"] = timed(lambda: mem.search(trajmem.Query(q1, FP), K), 2)
        out["b64_s"] = timed(lambda: mem.search(trajmem.Query(q64, FP), K), 2)
        out |= probe.done()
    elif name == "load-zarr":  # the keys stream into a spill file and are mapped
        os.environ.setdefault("TRAJMEM_SPILL", str(d / "spill"))
        probe = Probe()
        t0 = time.perf_counter()
        mem = trajmem.TrajectoryMemory.load(d / "memory.zarr", mmap=True, verify=False)
        out["load_s"] = time.perf_counter() - t0
        out["keys_mapped"] = isinstance(mem.keys, np.memmap)
        out["b1_s"] = timed(lambda: mem.search(trajmem.Query(q1, FP), K), 2)
        out["b64_s"] = timed(lambda: mem.search(trajmem.Query(q64, FP), K), 2)
        out |= probe.done()
    elif name == "append-h5":  # appends to a memory larger than RAM, then saved into the file
        os.environ.setdefault("TRAJMEM_SPILL", str(d / "spill"))
        evict(h5)
        probe = Probe()
        mem = trajmem.TrajectoryMemory.load(h5, mmap=True, verify=False)
        n0 = len(mem)
        more = np.load(keys_path, mmap_mode="r")
        traj = np.load(d / "trajectories.npy", mmap_mode="r")
        t0 = time.perf_counter()
        for s in range(0, 50_000, 10_000):  # 50k rows in chunks, as an ingest would
            mem.add_keys(np.asarray(more[s : s + 10_000]), np.asarray(traj[s : s + 10_000]), fingerprint=FP)
        out["add_50k_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mem.save(h5)  # appends the new rows into the file's reserved room
        out["save_append_s"] = time.perf_counter() - t0
        out["rows"] = [n0, len(mem)]
        out["b1_s"] = timed(lambda: mem.search(trajmem.Query(q1, FP), K), 2)
        out |= probe.done()
    elif name == "sharded":  # build and search a sharded memory larger than the limit on 2 workers
        import zarr
        from dask.distributed import Client, LocalCluster

        os.environ.setdefault("TRAJMEM_SPILL", str(d / "spill"))
        traj = np.load(d / "trajectories.npy", mmap_mode="r")
        src = zarr.open_array(str(d / "traj.zarr"), mode="w", shape=traj.shape, chunks=(50_000, 8, 3),
                              dtype="float32")  # fmt: skip
        for s in range(0, len(traj), 50_000):
            src[s : s + 50_000] = traj[s : s + 50_000]
        enc = trajmem.encoders.FourierEncoder(n_bands=42)  # 8 x 252 = 2,016-d keys: 8.1 GB at 1 M rows
        probe = Probe()
        with LocalCluster(n_workers=2, threads_per_worker=1, memory_limit="1.2GB", processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:  # fmt: skip
            t0 = time.perf_counter()
            report = trajmem.build_sharded(str(d / "traj.zarr"), enc, str(d / "sharded"), shard_rows=50_000,
                                           client=client, shard_format=SHARD_FORMAT)  # fmt: skip
            out["build_s"] = time.perf_counter() - t0
            out["shards"], out["rows_built"], out["shard_format"] = report.shards, report.rows, SHARD_FORMAT
            sm = trajmem.ShardedMemory.open(str(d / "sharded"), client=client)
            rows = np.array([7, len(traj) // 2 + 1, len(traj) - 1])
            q = trajmem.Query(enc.encode(np.asarray(traj[rows])), enc.fingerprint)
            t0 = time.perf_counter()
            res = sm.search(q, K)
            out["first_b3_s"] = time.perf_counter() - t0  # every worker loads (and checks) its shards
            out["top1_is_the_query_row"] = bool((res.ids[:, 0] == rows).all())
            t0 = time.perf_counter()
            again = sm.search(q, K)
            out["b3_s"] = time.perf_counter() - t0  # the shards stay loaded: a scan from disk
            out["same_result"] = bool((again.ids == res.ids).all() and (again.scores == res.scores).all())
            q64 = trajmem.Query(enc.encode(np.asarray(traj[:64]) + 0.05), enc.fingerprint)
            t0 = time.perf_counter()
            sm.search(q64, K)
            out["b64_s"] = time.perf_counter() - t0
            out["workers_alive"] = len(client.scheduler_info()["workers"])
            out["worker_rss_mb"] = [
                w["metrics"]["memory"] / 1e6 for w in client.scheduler_info()["workers"].values()
            ]
        out |= probe.done()
        peak = Path(os.environ.get("TRAJMEM_CGROUP", "")) / "memory.peak"
        if os.environ.get("TRAJMEM_CGROUP") and peak.exists():
            out["cgroup_peak_mb"] = int(peak.read_text()) / 1e6
    elif name == "reduced":
        import gc

        from trajmem.storage import random_access as ra

        probe = Probe()
        mem = trajmem.TrajectoryMemory.load(h5, mmap=True, verify=False)
        t0 = time.perf_counter()
        mem.add_index("reduced", dim=128, alpha=4.0, directory=True)  # saved beside the file
        out["build_s"] = time.perf_counter() - t0
        exact = mem.search(trajmem.Query(qs[:16], FP), K).ids
        full = mem.search(trajmem.Query(q64, FP), K).ids
        del mem
        gc.collect()  # unmapped: its pages can be evicted now
        for label, patch in (("twin", None), ("scan map", lambda a: a)):
            real = ra.random_access
            if patch is not None:
                ra.random_access = patch
            fresh = trajmem.TrajectoryMemory.load(h5, mmap=True, verify=False)
            fresh.add_index("reduced", dim=128, alpha=4.0, directory=True)  # the saved copy
            times, reads = [], []
            for i in range(8):  # cold: no key page of the file cached or mapped before the first
                drop_mapped(fresh, h5)
                r0 = Probe._read_bytes()
                t0 = time.perf_counter()
                res = fresh.search(trajmem.Query(qs[i : i + 1], FP), K, index="reduced")
                times.append(time.perf_counter() - t0)
                reads.append((Probe._read_bytes() - r0) / 1e6)
                assert (res.ids[0] == exact[i]).mean() >= 0.99
            ra.random_access = real
            out[f"b1_cold_s ({label})"] = float(np.median(times))
            out[f"b1_cold_read_mb ({label})"] = float(np.median(reads))
            if patch is None:
                res = fresh.search(trajmem.Query(q64, FP), K, index="reduced")
                out["b64_warm_s"] = timed(lambda: fresh.search(trajmem.Query(q64, FP), K, index="reduced"), 2)
                out["recall@300"] = float(
                    np.mean([len(np.intersect1d(a, b)) / K for a, b in zip(res.ids, full)])
                )
            del fresh
            gc.collect()
        out |= probe.done()
    else:
        raise SystemExit(f"unknown step {name!r}")
    return out


# -- the driver ---------------------------------------------------------------------------------
def make(d: Path, rows: int, dim: int) -> None:
    """Structured unit keys (a smooth function of 16 numbers), trajectories and 64 queries."""
    from trajmem.keys import normalize

    d.mkdir(parents=True, exist_ok=True)
    if (d / "keys.npy").exists() and np.load(d / "keys.npy", mmap_mode="r").shape == (rows, dim):
        return
    rng = np.random.default_rng(42)
    w = rng.standard_normal((16, dim)).astype(np.float32) / 2
    keys = np.lib.format.open_memmap(d / "keys.npy", mode="w+", dtype=np.float32, shape=(rows, dim))
    traj = np.lib.format.open_memmap(d / "trajectories.npy", mode="w+", dtype=np.float32, shape=(rows, 8, 3))
    from tqdm import tqdm

    for s in tqdm(range(0, rows, 20000), desc="keys", unit="chunk"):
        c = rng.standard_normal((min(20000, rows - s), 16)).astype(np.float32)
        keys[s : s + len(c)] = normalize(np.tanh(c @ w), "flat", (1, dim))
        t = np.zeros((len(c), 8, 3), np.float32)
        t[..., 0] = np.cumsum(np.abs(c[:, :8]) + 0.5, axis=1)
        traj[s : s + len(c)] = t
    keys.flush()
    traj.flush()
    q = rng.standard_normal((64, 16)).astype(np.float32)
    np.save(
        d / "queries.npy", normalize(np.tanh(q @ w) + 0.05 * rng.standard_normal((64, dim)), "flat", (1, dim))
    )


def cgroup(limit: int) -> tuple[Path | None, str]:
    """A writable memory cgroup with ``limit`` bytes, and which kind it is."""
    own = {}
    for line in Path("/proc/self/cgroup").read_text().splitlines():
        _, ctrl, path = line.split(":", 2)
        own[ctrl] = path
    tries = []
    if "" in own:
        tries.append((Path("/sys/fs/cgroup") / own[""].lstrip("/"), "memory.max", "v2"))
        tries.append((Path("/sys/fs/cgroup/unified") / own[""].lstrip("/"), "memory.max", "v2"))
    for ctrl, path in own.items():
        if "memory" in ctrl.split(","):
            tries.append((Path("/sys/fs/cgroup/memory") / path.lstrip("/"), "memory.limit_in_bytes", "v1"))
    for base, knob, kind in tries:
        cg = base / f"trajmem-bench-{os.getpid()}"
        try:
            if not (base / "cgroup.procs").exists():
                continue  # not a cgroup file system (a plain directory would accept anything)
            cg.mkdir(exist_ok=True)
            if not (cg / knob).exists():  # a real cgroup makes its knobs itself
                cg.rmdir()
                continue
            fd = os.open(cg / knob, os.O_WRONLY)  # never O_CREAT
            try:
                os.write(fd, str(limit).encode())
            finally:
                os.close(fd)
            if kind == "v1" and (cg / "memory.memsw.limit_in_bytes").exists():
                try:
                    fd = os.open(cg / "memory.memsw.limit_in_bytes", os.O_WRONLY)
                    os.write(fd, str(limit).encode())
                    os.close(fd)
                except OSError:
                    pass
            return cg, kind
        except OSError:
            continue
    return None, "none (unlimited: no writable memory cgroup)"


#: steps that only read: run once per turn with ``--repeat`` (the others write, once)
REPEATED = ("numpy", "faiss", "trajmem-exact", "load-h5", "load-zarr", "reduced")


def _summary(turns: list[dict]) -> dict:
    """One row for a step run in several turns: the median of each number over the turns that
    completed (the first turn's row where only one did); the status of the worst turn."""
    ok = [t for t in turns if t["status"] == "ok"]
    if len(ok) < len(turns):
        return {**next(t for t in turns if t["status"] != "ok"), "turns": len(turns), "turns_ok": len(ok)}
    if len(ok) == 1:
        return {**ok[0], "turns": 1}
    out = {"step": ok[0]["step"], "status": "ok", "turns": len(ok)}
    for key, value in ok[0].items():
        if key in out:
            continue
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out[key] = float(np.median([t[key] for t in ok if key in t]))
        else:
            out[key] = value
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=2048)
    ap.add_argument("--limit-gb", type=float, default=3.0)
    ap.add_argument(
        "--dir", default="/tmp/trajmem-beyond-ram", help="where the keys and memories are written"
    )
    ap.add_argument(
        "--steps",
        default="numpy,faiss,trajmem-exact,save-h5,load-h5,reduced,save-zarr,load-zarr,append-h5,sharded",
    )
    ap.add_argument(
        "--repeat", type=int, default=1, help="run the read-only steps this many times in turns (medians)"
    )
    ap.add_argument("--step", default=None, help=argparse.SUPPRESS)  # inside a child process
    ap.add_argument("--cgroup", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    d = Path(a.dir)
    if a.step:  # a child: join the cgroup, run, print JSON
        if a.cgroup:
            (Path(a.cgroup) / "cgroup.procs").write_text(str(os.getpid()))
            os.environ["TRAJMEM_CGROUP"] = a.cgroup  # the workers a step starts join it too
        print(json.dumps(step(a.step, d)))
        return {}
    t0 = time.perf_counter()
    make(d, a.rows, a.dim)
    made = time.perf_counter() - t0
    cg, kind = cgroup(int(a.limit_gb * 1e9))
    runs: dict[str, list[dict]] = {}
    order = a.steps.split(",")
    try:
        for rep in range(a.repeat):  # the timed steps in turns: a drift of the VM's disk hits all alike
            for name in order:
                if rep and name not in REPEATED:
                    continue
                cmd = [sys.executable, __file__, "--step", name, "--dir", str(d)]
                cmd += ["--cgroup", str(cg)] if cg else []
                t1 = time.perf_counter()
                done = subprocess.run(cmd, capture_output=True, text=True)
                wall = time.perf_counter() - t1
                if done.returncode == 0:
                    got = json.loads(done.stdout.strip().splitlines()[-1])
                    row = {"step": name, "status": "ok", "wall_s": wall, **got}
                else:
                    why = (
                        "killed (memory limit)"
                        if done.returncode in (-9, 137)
                        else f"failed ({done.returncode})"
                    )
                    row = {"step": name, "status": why, "wall_s": wall, "stderr": done.stderr[-2000:]}
                runs.setdefault(name, []).append(row)
                print({"turn": rep + 1, **row}, flush=True)
    finally:
        if cg:
            try:
                cg.rmdir()
            except OSError:
                pass
    rows = [_summary(runs[name]) for name in order if name in runs]
    base = {r["step"]: r for r in rows if r["status"] == "ok"}
    if "numpy" in runs:
        for name in order:
            if name == "numpy" or name not in base:
                continue
            for b in ("b1_s", "b64_s"):  # paired: each turn's step against that turn's numpy
                pairs = [
                    x[b] / y[b]
                    for x, y in zip(runs[name], runs["numpy"])
                    if x["status"] == y["status"] == "ok" and b in x
                ]
                if pairs:
                    base[name][f"{b[:-2]} vs numpy"] = float(np.median(pairs))
                    base[name][f"{b[:-2]} vs numpy, turns"] = pairs
    cols = [
        "step",
        "status",
        "turns",
        "wall_s",
        "peak_anon_mb",
        "read_mb",
        "b1_s",
        "b64_s",
        "b1 vs numpy",
        "b64 vs numpy",
    ]
    print(
        f"\n{a.rows:,} x {a.dim:,} float32 keys ({a.rows * a.dim * 4 / 1e9:.1f} GB), "
        f"limit {a.limit_gb} GB ({kind})"
    )
    print_table([{c: r.get(c, "") for c in cols} for r in rows], cols)
    for extra in ("reduced", "sharded"):  # their own figures, one table each
        row = base.get(extra)
        if row:
            print_table([{k: v for k, v in row.items() if k != "stderr"}], [k for k in row if k != "stderr"])
    payload = {
        "rows": a.rows,
        "dim": a.dim,
        "limit_gb": a.limit_gb,
        "cgroup": kind,
        "make_s": made,
        "repeat": a.repeat,
        "steps": rows,
        "turns": runs,
    }
    path = write_json("bench_beyond_ram", payload, a.out)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
