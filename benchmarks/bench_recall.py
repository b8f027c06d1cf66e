"""What candidate sets can reach on real data: minADE@K and coverage for two memories (the
training logs of the real windows; the nuPlan vocabulary), three producers (oracle, constant
velocity, medoid) and two encoders (Fourier; the trained Stage-1 encoder from the cache).

    python benchmarks/bench_recall.py

Queries are the held-out logs of real_windows.npz (split by log, seed 42), never memory rows.
The Stage-1 encoder is read from $TRAJMEM_CACHE/encoders/stage1-small (regenerate it with
`python benchmarks/bench_stage1.py --epochs 200 --lr 1e-3`); without it, that encoder's rows
are skipped with a note. Writes benchmarks/results/bench_recall.json and two plots beside it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem.cache import cache_dir  # noqa: E402
from trajmem.plots import plot_candidates_bev, plot_min_ade_vs_k  # noqa: E402
from trajmem.producers import ConstantVelocityProducer, MedoidProducer, OracleProducer  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KS = (1, 5, 10, 50, 100, 200, 300)


def encoders():
    out = {"Fourier": trajmem.encoders.FourierEncoder()}
    ckpt = cache_dir("encoders", "stage1-small")
    if (ckpt / "model.safetensors").exists():
        try:
            out["Stage-1 (small, trained)"] = trajmem.encoders.TrajectoryEncoder.load(ckpt)
        except ImportError:
            print("torch is not installed: skipping the Stage-1 encoder")
    else:
        print(f"no trained Stage-1 encoder in {ckpt}: skipping it (see this script's docstring)")
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    w = trajmem.data.load_windows(Path(args.data) / "real_windows.npz")
    vocab = trajmem.data.from_navsim_poses(
        np.load(Path(args.data) / "vocab_nuplan_8192.npy", allow_pickle=False)
    )
    tr, te = trajmem.data.split_by_log(w.log_keys, groups=w.source, seed=42)
    train, test = w.subset(tr), w.subset(te)
    memories = {
        "real windows (train logs)": (train.future, train.metadata()),
        "nuPlan vocabulary (8,192)": (vocab, None),
    }
    rows, curves, example = [], {}, None
    for enc_name, enc in encoders().items():
        for mem_name, (traj, meta) in memories.items():
            mem = trajmem.TrajectoryMemory.build(traj, enc, metadata=meta, progress=False)
            for prod in (OracleProducer(enc), ConstantVelocityProducer(enc), MedoidProducer(mem)):
                res = mem.search(prod.produce(test), 300)
                st = trajmem.stats.candidate_stats(res, test.future, ks=KS, ego_speed=test.speed)
                rows.append(
                    {
                        "encoder": enc_name,
                        "memory": mem_name,
                        "producer": prod.name,
                        **{f"minADE@{k}": st[f"minADE@{k}"] for k in KS},
                        **{c: st[c] for c in ("coverage@0.5m", "coverage@1m", "coverage@2m")},
                        "distinct@50": st["distinct"],
                    }
                )
                if mem_name.startswith("real"):
                    curves[f"{prod.name} ({enc_name})"] = (KS, [st[f"minADE@{k}"] for k in KS])
                if example is None and prod.name == "constant_velocity" and mem_name.startswith("real"):
                    example = res
    RESULTS.mkdir(parents=True, exist_ok=True)
    p1 = RESULTS / "recall_min_ade_vs_k.png"
    plot_min_ade_vs_k(curves, p1, title=f"minADE@K on {len(test)} held-out real windows")
    scene = int(np.argmax(np.abs(test.future[:, -1, 1])))  # the most lateral scene: a turn
    chosen = example.trajectories[scene, 0]
    p2 = RESULTS / "recall_bev.png"
    plot_candidates_bev(
        example.trajectories[scene, :50],
        test.future[scene],
        p2,
        chosen=chosen,
        history=test.history[scene],
        title="constant-velocity query: top-50, chosen = top-1",
    )
    cols = ["encoder", "memory", "producer", *[f"minADE@{k}" for k in KS]]
    print(
        f"\n{len(test)} held-out windows from {len(set(test.log_keys))} logs; memory of "
        f"{len(train):,} training windows or the 8,192-trajectory nuPlan vocabulary\n"
    )
    t1 = print_table(rows, cols)
    print()
    t2 = print_table(
        rows, ["encoder", "memory", "producer", "coverage@0.5m", "coverage@1m", "coverage@2m", "distinct@50"]
    )
    payload = {"rows": rows, "tables": [t1, t2], "plots": [str(p1), str(p2)]}
    write_json("bench_recall", payload, args.out)
    print(f"plots: {p1}, {p2}")
    return payload


if __name__ == "__main__":
    main()
