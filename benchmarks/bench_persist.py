"""Persistence at paper scale: save, open (mmap), verification, first and steady queries, sizes.

    python benchmarks/bench_persist.py                 # N = 110,335, d = 8,192 (3.6 GB float32)
    python benchmarks/bench_persist.py --n 20000       # a quicker look

Keys are seeded random unit vectors. The first query after an mmap open is measured cold: the
file's pages are evicted from the page cache first (posix_fadvise DONTNEED), so it includes
reading the keys from disk. Writes ``benchmarks/results/bench_persist.json``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import median_time, print_table, write_json  # the script folder is on sys.path
from bench_search import random_unit_keys  # noqa: E402

import trajmem  # noqa: E402
from trajmem.storage import schema  # noqa: E402


def evict(path: Path) -> None:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for f in files:
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def disk_bytes(path: Path) -> int:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return sum(f.stat().st_blocks * 512 for f in files)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=110_335)
    ap.add_argument("--dim", type=int, default=8192)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--dir", default=None, help="where to write the files (default: a temp dir)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    work = Path(args.dir or tempfile.mkdtemp(prefix="trajmem-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    keys = random_unit_keys(args.n, args.dim)
    traj = trajmem.synth.generate(min(args.n, 20000), seed=42).future
    traj = np.resize(traj, (args.n, 8, 3))
    mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint="bench", latent_shape=(8, args.dim // 8))
    del keys
    gb = mem.keys.nbytes / 1e9
    q = trajmem.Query(random_unit_keys(1, args.dim, seed=5), "bench")
    rows = []
    try:
        for ext in ("h5", "zarr"):
            path = work / f"memory.{ext}"
            t0 = time.perf_counter()
            mem.save(path)
            t_save = time.perf_counter() - t0
            evict(path)
            mmap = ext == "h5"
            t0 = time.perf_counter()
            m = trajmem.TrajectoryMemory.load(path, verify=False, mmap=mmap)
            t_open = time.perf_counter() - t0
            t0 = time.perf_counter()
            m.search(q, args.k)
            t_first = time.perf_counter() - t0
            t_steady = median_time(lambda m=m: m.search(q, args.k), repeat=5)
            t0 = time.perf_counter()
            trajmem.TrajectoryMemory.load(path, verify=True, mmap=mmap)
            t_verify_load = time.perf_counter() - t0
            info = trajmem.TrajectoryMemory.inspect(path)
            t0 = time.perf_counter()
            for _ in range(20):
                trajmem.TrajectoryMemory.inspect(path)
            t_inspect = (time.perf_counter() - t0) / 20
            # verification throughput on warm pages: checksums of the keys alone
            spec = trajmem.storage.read_header(path).arrays["keys"]
            t0 = time.perf_counter()
            schema.verify_blocks(m.keys, spec, "keys", str(path))
            t_ver = time.perf_counter() - t0
            rows.append(
                {
                    "container": "HDF5 (mmap)" if mmap else "zarr v3 (read into RAM)",
                    "save_s": t_save,
                    "open_s": t_open,
                    "inspect_ms": 1e3 * t_inspect,
                    "verify_GB/s": gb / t_ver,
                    "load+verify_s": t_verify_load,
                    "first_query_ms": 1e3 * t_first,
                    "steady_query_ms": 1e3 * t_steady,
                    "file_GB": info.bytes_on_disk / 1e9,
                    "disk_GB": disk_bytes(path) / 1e9,
                }
            )
            del m
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    finally:
        if args.dir is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"\nN = {args.n:,}, d = {args.dim:,} ({gb:.2f} GB float32 keys), k = {args.k}\n")
    table = print_table(
        rows,
        [
            "container",
            "save_s",
            "open_s",
            "inspect_ms",
            "verify_GB/s",
            "load+verify_s",
            "first_query_ms",
            "steady_query_ms",
            "file_GB",
            "disk_GB",
        ],
    )
    payload = {"n": args.n, "dim": args.dim, "k": args.k, "rows": rows, "table": table}
    write_json("bench_persist", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
