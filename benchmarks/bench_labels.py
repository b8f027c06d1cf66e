"""Candidate labels on the seven nuScenes scenes: the built-in evaluator (NAVSIM v2.2's
definitions) labels the top-300 candidates of every eligible scene time (2 s of history, 4 s
of future).

    python benchmarks/bench_labels.py                 # every eligible scene time
    python benchmarks/bench_labels.py --stride 5      # every 5th (a quicker look)

Memory: the nuPlan vocabulary and every real window of ../shared/data (12,616 trajectories,
Fourier keys; no nuScenes log in it). Query: the constant-velocity producer. Reported: label
throughput (candidates per second, this machine, one process), the distribution of every
sub-score over all labelled candidates, the logged human trajectory's sub-scores and PDMS per
scene, and a histogram plot (benchmarks/results/labels_hist.png). Labels are written to
$TRAJMEM_CACHE/labels/nuscenes-cv-top300.h5 with their provenance.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path

from trajmem.cache import cache_dir  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SUB = ("nc", "dac", "ttc", "c", "ep", "pdms", "ddc", "lk", "hc", "epdms")


def main(argv: list[str] | None = None) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trajmem.producers import ConstantVelocityProducer
    from trajmem_models.cli import default_memory
    from trajmem_models.labels import load_scenes
    from trajmem_models.labels.job import label_scenes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    data = Path(a.data)
    scenes = load_scenes(data / "scenes_nuscenes_mini")
    mem, enc = default_memory(data)
    labels, timing = label_scenes(
        scenes, mem, ConstantVelocityProducer(enc), k=a.k, stride=a.stride, producer_name="constant_velocity"
    )
    path = labels.save(cache_dir("labels") / f"nuscenes-cv-top{a.k}-stride{a.stride}.h5")
    dist_rows = []
    for f in SUB:
        v = labels.scores[f].ravel()
        row = {"sub-score": f.upper(), "mean": float(v.mean())}
        for level in (0.0, 0.5, 1.0):
            row[f"share={level:g}"] = float(np.mean(v == level))
        dist_rows.append(row)
    human_rows = []
    for sc in scenes:
        sel = labels.scene == sc.name
        human_rows.append(
            {
                "scene": sc.name,
                "scene times": int(sel.sum()),
                **{f.upper(): 100 * float(labels.human[f][sel].mean()) for f in SUB},
            }
        )
    human_rows.append(
        {
            "scene": "pooled",
            "scene times": len(labels.t),
            **{f.upper(): 100 * float(labels.human[f].mean()) for f in SUB},
        }
    )
    print(
        f"\n{len(labels.t)} scene times x {a.k} candidates = {timing['candidates']:,} labelled in "
        f"{timing['label_seconds']:.0f} s: {timing['candidates_per_s']:.0f} candidates/s (1 process)"
    )
    print("\nSub-scores of all labelled candidates (constant-velocity top-300)")
    t1 = print_table(dist_rows, ["sub-score", "mean", "share=0", "share=0.5", "share=1"])
    print("\nThe logged human trajectory (x100)")
    t2 = print_table(human_rows, ["scene", "scene times", *[f.upper() for f in SUB]])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    axes[0].hist(labels.scores["pdms"].ravel(), bins=40, color="tab:blue")
    axes[0].set_title("PDMS of candidates")
    axes[1].bar([f.upper() for f in SUB[:5]], [labels.scores[f].mean() for f in SUB[:5]], color="tab:green")
    axes[1].set_title("mean sub-score of candidates")
    axes[2].hist(labels.scores["progress"].ravel(), bins=40, color="tab:orange")
    axes[2].set_title("progress along the route (m)")
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "labels_hist.png", dpi=110)
    payload = {
        "timing": timing,
        "distribution": dist_rows,
        "human": human_rows,
        "tables": [t1, t2],
        "labels": str(path),
        "provenance": labels.provenance,
    }
    write_json("bench_labels", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
