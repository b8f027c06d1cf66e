"""A selection run's saved planner in open loop, apart from its training: on the seven real
nuScenes scenes (what transfers from simulation) or on the run's own held-out scenes.

    python benchmarks/bench_selection.py --roads ... --out runs/roads.json   # trains, saves the planner
    python benchmarks/bench_planner_open_loop.py --run runs/roads.json                 # nuScenes
    python benchmarks/bench_planner_open_loop.py --run runs/roads.json --split test --k 1  # intent@1 vs CV

The run's saved planner (``<checkpoints>/planner``) and its memory rebuilt from its training
scenes (:mod:`stages.saved_planner`). ``--split nuscenes``: every ``--stride``-th eligible time
of each scene of ``<data>/scenes_nuscenes_mini`` (converted from ScenarioNet's nuScenes mini, see
../shared/data/README.md); ``--split test`` / ``test-same-roads``: the run's held-out scenes
(new roads / training roads with ``--roads``) at its ``--stride``. Labelled by the built-in
evaluator. Rows: constant velocity into the memory at K = 1, the intent predictor at K = 1 and,
with ``--k`` above 1 (default: the run's K), the full planner (the run's fused scorer and
Platt-scaled gate at its validation τ, least-risk fallback) at K = 10, 50 and ``--k``, the
oracle-best of each and the logged driver; 95 % bootstrap intervals over scenes and the paired
differences intent@1 − constant velocity and full planner − intent@1 (the same scene times).
``--k 1`` labels one candidate per query: the intent-against-constant-velocity comparison on
every held-out scene in minutes. Nothing is chosen here. Writes
``results/bench_planner_open_loop.json``.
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
    ap.add_argument("--split", choices=("nuscenes", "test", "test-same-roads"), default="nuscenes")
    ap.add_argument(
        "--stride",
        type=int,
        default=None,
        help="every STRIDE-th eligible time (default: 10 on nuScenes, the run's own on its scenes)",
    )
    ap.add_argument("--k", type=int, default=None, help="candidates per query (default: the run's K)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def held_out(a: argparse.Namespace, c: argparse.Namespace) -> tuple[list, dict[str, str]]:
    """The scenes of ``a.split`` and their files: the seven nuScenes scenes, or the run's
    held-out scenes (made again from the cache, as the run made them)."""
    from stages.scenes import make_splits

    from trajmem_models.labels import load_scenes
    from trajmem_models.sim import ENVS, split_seeds

    if a.split == "nuscenes":
        where = Path(a.data) / "scenes_nuscenes_mini"
        if not where.is_dir():
            raise SystemExit(f"no nuScenes scenes at {str(where)!r} (see ../shared/data/README.md)")
        real = load_scenes(where)
        return real, {sc.name: str(where / f"{sc.name}.npz") for sc in real}
    if a.split == "test-same-roads" and not c.same_roads_test:
        raise SystemExit("--split test-same-roads needs a run with --same-roads-test")
    import bench_selection  # the script folder is on sys.path

    envs = sorted(ENVS)
    seeds: dict = split_seeds(c.train, c.test, envs, n_validation=c.validation, test_start=c.test_seeds)
    if c.roads:
        seeds = bench_selection.on_roads(seeds, envs, c.same_roads_test)
    seeds = {key: v for key, v in seeds.items() if key[1] == a.split}
    split, paths, _ = make_splits(seeds, (a.split,), c.duration, a.workers)
    return split[a.split], paths


def main(argv: list[str] | None = None) -> dict:
    from stages import selection as sel
    from stages.saved_planner import memory_of, planner_parts, run_config
    from stages.scenes import SUB, Labeller

    from trajmem_models.protocol import paired_difference

    a = parse(argv)
    c, planner, run_k = run_config(a.run)
    k = run_k if a.k is None else a.k
    if not 1 <= k <= run_k:
        raise SystemExit(f"--k must be in 1..{run_k} (the run's K), got {k}")
    scenes, paths = held_out(a, c)
    stride = a.stride or (10 if a.split == "nuscenes" else c.stride)
    mem, enc = memory_of(c, planner.parent, a.workers)
    pred, vec, (scorer, gate, tau), recipe = planner_parts(planner, enc)
    label = Labeller(paths, a.workers)
    pools = sel.Pools(mem, (pred, vec), label, k)
    items = pools.evaluated(scenes, stride)  # the intent predictor's top-K, labelled
    cv_pools = sel.Pools(mem, (pred, vec), label, 1)  # constant velocity's top-1 only
    cv = cv_pools.of_producer(trajmem.ConstantVelocityProducer(enc), scenes, stride)
    label.close()
    rows = sel.Rows(items)
    rows.record("constant velocity, K=1", [np.zeros(len(p["times"]), int) for p in cv], lambda z: z, cv)
    rows.record("intent, K=1", [np.zeros(len(p["times"]), int) for p in items], lambda z: z)
    ks = (tuple(kk for kk in (10, 50) if kk < k) + (k,)) if k > 1 else ()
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
    on = rows.scene_of
    pdms = {n: 100 * v["pdms"] for n, v in rows.per_row.items()}
    diffs = {"intent@1 - constant velocity": paired_difference(
        pdms["intent, K=1"], pdms["constant velocity, K=1"], on)}  # fmt: skip
    if ks:
        diffs["full planner - intent@1"] = paired_difference(
            pdms[f"{recipe}: full planner, K={k}"], pdms["intent, K=1"], on
        )
    print(f"\n{a.split}: {len(set(on))} scenes, {len(on)} scene times, K = {k} (run {a.run})")
    print_table(table, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP"])
    for n, d in diffs.items():
        print(f"{n} (paired): {d.mean:+.2f} ({d.lo:+.2f} to {d.hi:+.2f})")
    payload = {"config": vars(a), "run_config": vars(c), "planner": str(planner), "k": k,
               "scenes": sorted({sc.name for sc in scenes}), "scene_times": len(on), "table": table,
               "differences": {n: d.as_dict() for n, d in diffs.items()}}  # fmt: skip
    write_json("bench_planner_open_loop", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
