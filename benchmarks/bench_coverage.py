"""Which kind of memory covers held-out driving best for its size?

    python benchmarks/bench_coverage.py

From the training logs of ../shared/data/real_windows.npz (split by log, seed 42): the full
memory; near-duplicate merges at 0.1 m and 0.5 m ADE; k-means vocabularies of K = 64, 128, 256,
512 (FAISS, seeded; fitted on the training windows plus their kinematic augmentations, since
the 4,460 windows alone support at most K = 114 at 39 trajectories per centre — K = 64 is also
fitted on the windows alone); the augmented memory (windows + augmentations); and the nuPlan
vocabulary (8,192 k-means centres of nuPlan) as a memory of its own. Queries: the held-out
logs. Prints the table, writes benchmarks/results/bench_coverage.json and coverage_vs_size.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem.construct import augment, kmeans_vocabulary, merge_near_duplicates  # noqa: E402
from trajmem.coverage import coverage_report  # noqa: E402
from trajmem.plots import plot_coverage_vs_size  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    w = trajmem.data.load_windows(Path(args.data) / "real_windows.npz")
    tr, te = trajmem.data.split_by_log(w.log_keys, groups=w.source, seed=42)
    train, queries = w.future[tr], w.future[te]
    aug = augment(train)
    augmented = np.concatenate([train, aug.trajectories])
    memories: list[tuple[str, str, np.ndarray]] = [("full", "recorded windows", train)]
    for tol in (0.1, 0.5):
        m = merge_near_duplicates(train, tol)
        memories.append(("deduplicated", f"merged within {tol:g} m", train[m.keep]))
    memories.append(("k-means", "K = 64 (windows only)", kmeans_vocabulary(train, 64).centres))
    for k in (64, 128, 256, 512):
        memories.append(
            ("k-means", f"K = {k} (windows + augmentations)", kmeans_vocabulary(augmented, k).centres)
        )
    memories.append(("augmented", "windows + augmentations", augmented))
    vocab = trajmem.data.from_navsim_poses(
        np.load(Path(args.data) / "vocab_nuplan_8192.npy", allow_pickle=False)
    )
    memories.append(("nuPlan vocabulary", "8,192 k-means centres of nuPlan", vocab))
    rows = []
    for kind, what, traj in memories:
        rows.append({"kind": kind, "memory": what, **coverage_report(traj, queries)})
    series: dict[str, tuple[list[float], list[float]]] = {}
    for r in rows:
        s = series.setdefault(r["kind"], ([], []))
        s[0].append(r["size"])
        s[1].append(r["coverage@1m"])
    RESULTS.mkdir(parents=True, exist_ok=True)
    plot = RESULTS / "coverage_vs_size.png"
    plot_coverage_vs_size(series, plot, title=f"coverage of {len(queries)} held-out real windows")
    print(
        f"\n{len(queries)} held-out windows ({len(set(w.log_keys[te]))} logs); "
        f"{len(train):,} training windows, {len(aug.trajectories):,} augmentations\n"
    )
    table = print_table(
        rows,
        [
            "kind",
            "memory",
            "size",
            "ade_mean",
            "ade_median",
            "ade_p90",
            "fde_mean",
            "coverage@0.5m",
            "coverage@1m",
            "coverage@2m",
        ],
    )
    payload = {"rows": rows, "table": table, "plot": str(plot)}
    write_json("bench_coverage", payload, args.out)
    print(f"plot: {plot}")
    return payload


if __name__ == "__main__":
    main()
