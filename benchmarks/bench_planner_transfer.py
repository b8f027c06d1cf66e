"""What a selection run's planner, trained on simulated scenes, does on the seven real nuScenes
scenes: open-loop PDMS of constant velocity, intent@1, the full planner and the oracle-best.

    python benchmarks/bench_selection.py --roads ... --out runs/roads.json   # trains, saves the planner
    python benchmarks/bench_planner_transfer.py --run runs/roads.json

The run's saved planner (``<checkpoints>/planner``) and its memory rebuilt from its training
scenes (:mod:`stages.saved_planner`); every ``--stride``-th eligible time of each scene of
``<data>/scenes_nuscenes_mini`` (converted from ScenarioNet's nuScenes mini, see
../shared/data/README.md), labelled by the built-in evaluator. Rows: constant velocity into the
memory at K = 1, the intent predictor at K = 1, the full planner (the run's fused scorer and
Platt-scaled gate at its validation τ, least-risk fallback) at K = 10, 50 and the run's K, the
oracle-best of K and the logged driver; 95 % bootstrap intervals over the scenes (seven: wide)
and the paired difference full planner − intent@1. Nothing is chosen here. Writes
``results/bench_planner_transfer.json``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path

import trajmem

#: the real data, beside the repository (../shared/data)
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="the JSON a bench_selection.py run wrote (its --out)")
    ap.add_argument("--data", default=str(DATA), help="real data (its scenes_nuscenes_mini/)")
    ap.add_argument("--stride", type=int, default=10, help="evaluate every STRIDE-th eligible time")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    from stages import selection as sel
    from stages.saved_planner import memory_of, planner_parts, run_config
    from stages.scenes import SUB, Labeller

    from trajmem_models.labels import load_scenes
    from trajmem_models.protocol import paired_difference

    a = parse(argv)
    c, planner, k = run_config(a.run)
    where = Path(a.data) / "scenes_nuscenes_mini"
    if not where.is_dir():
        raise SystemExit(f"no nuScenes scenes at {str(where)!r} (see ../shared/data/README.md)")
    real = load_scenes(where)
    mem, enc = memory_of(c, planner.parent, a.workers)
    pred, vec, (scorer, gate, tau), recipe = planner_parts(planner, enc)
    label = Labeller({sc.name: str(where / f"{sc.name}.npz") for sc in real}, a.workers)
    pools = sel.Pools(mem, (pred, vec), label, k)
    items = pools.evaluated(real, a.stride)  # the intent predictor's top-K, labelled
    cv = pools.of_producer(trajmem.ConstantVelocityProducer(enc), real, a.stride)
    label.close()
    rows = sel.Rows(items)
    rows.record("constant velocity, K=1", [np.zeros(len(p["times"]), int) for p in cv], lambda z: z, cv)
    rows.record("intent, K=1", [np.zeros(len(p["times"]), int) for p in items], lambda z: z)
    ks = tuple(kk for kk in (10, 50) if kk < k) + (k,)
    for kk in ks:

        def full(p: dict, kk: int = kk) -> np.ndarray:
            res, ctx = sel.head(p["res"], kk), sel.context(p)
            fp = gate.failure_probability(res, ctx)
            chosen = trajmem.select(res, scores=scorer.score(res, ctx), failure_probability=fp, tau=tau,
                                    fallback="least_risk")  # fmt: skip
            return chosen.index

        rows.record(f"{recipe}: full planner, K={kk}", items, full)
        rows.record(
            f"oracle-best, K={kk}", [p["labels"]["pdms"][:, :kk] for p in items], lambda lab: lab.argmax(1)
        )
    rows.per_row["logged driver"] = {f: np.concatenate([p["human"][f] for p in items]) for f in SUB}
    table = sel.table(rows)
    scenes = rows.scene_of
    diff = paired_difference(
        100 * rows.per_row[f"{recipe}: full planner, K={k}"]["pdms"],
        100 * rows.per_row["intent, K=1"]["pdms"],
        scenes,
    )
    print(f"\n{len(set(scenes))} nuScenes scenes, {len(scenes)} scene times, K = {k} (run {a.run})")
    print_table(table, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP"])
    print(f"full planner - intent@1 (paired): {diff.mean:+.2f} ({diff.lo:+.2f} to {diff.hi:+.2f})")
    payload = {"config": vars(a), "run_config": vars(c), "planner": str(planner), "k": k,
               "scenes": sorted({sc.name for sc in real}), "scene_times": len(scenes), "table": table,
               "full_minus_intent": diff.as_dict()}  # fmt: skip
    write_json("bench_planner_transfer", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
