"""Encoding throughput of the Stage-1 trajectory encoder (paper size and small), this machine.

    python benchmarks/bench_encode.py             # 2,048 trajectories per size, batch 256
    python benchmarks/bench_encode.py --n 512     # quicker

Weights are seeded random (speed does not depend on them); encoding is float32, eval mode,
no gradients. Prints trajectories per second and the implied time of a 110,335-trajectory
memory build; writes ``benchmarks/results/bench_encode.json``.
"""

from __future__ import annotations

import argparse
import os
import time

from _common import print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem.encoders import FourierEncoder, TrajectoryEncoder, TrajectoryEncoderConfig  # noqa: E402

PAPER_N = 110_335


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2048)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    traj = trajmem.synth.generate(args.n, seed=42).future
    rows = []
    for name, enc in (
        ("paper (width 1024, 4 blocks)", TrajectoryEncoder(TrajectoryEncoderConfig())),
        ("small (width 128, 2 blocks)", TrajectoryEncoder(TrajectoryEncoderConfig.small())),
        ("Fourier (numpy, no weights)", FourierEncoder()),
    ):
        kw = {"batch_size": args.batch} if isinstance(enc, TrajectoryEncoder) else {}
        enc.encode(traj[: min(64, args.n)], **kw)  # warm-up
        t0 = time.perf_counter()
        enc.encode(traj, **kw)
        dt = time.perf_counter() - t0
        is_torch = isinstance(enc, TrajectoryEncoder)
        params = sum(p.numel() for p in enc.encoder.parameters()) if is_torch else 0
        rows.append(
            {
                "encoder": name,
                "params_M": params / 1e6,
                "traj_per_s": args.n / dt,
                "ms_per_traj": 1e3 * dt / args.n,
                "build_110k_min": PAPER_N * dt / args.n / 60,
            }
        )
    print(f"\n{args.n:,} trajectories, batch {args.batch}, {torch.get_num_threads()} threads, float32\n")
    table = print_table(rows, ["encoder", "params_M", "traj_per_s", "ms_per_traj", "build_110k_min"])
    payload = {"n": args.n, "batch": args.batch, "rows": rows, "table": table}
    write_json("bench_encode", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
