"""The selection stage under a protocol that cannot be tuned on the test set: the K-curve of
the full planner on simulated scenes (highway-env), every choice made on validation scenes.

    python benchmarks/bench_selection.py                               # 2,000 / 300 / 600 scenes
    python benchmarks/bench_selection.py --train 48 --validation 16 --test 16 --keys fourier \\
        --epochs 1 --stage1-epochs 1 --duration 6                     # a quick look (~1 min)
    python benchmarks/bench_selection.py --test-seeds 100000           # test scenes nobody looked at
    python benchmarks/bench_selection.py --test 1600 --producer-scenes 600  # a tighter interval
    python benchmarks/bench_selection.py --roads --same-roads-test 300 --closed-loop 50  # new roads

Splits by seed (``trajmem_models.sim.split_seeds`` with ``n_validation``): **train** (the
memory, the intent predictors, the scorer and gate), **validation** (no model trains on it;
every choice — fusion weights, temperature, gate threshold, calibration — is made there) and
**test** (evaluated once, after every choice is fixed; ``--test-seeds START`` takes the test
seeds from ``START`` on).

Selection, two recipes side by side:
- ``paper``: the decoder scorer (attention across candidates) and the paper's gate (attention
  across candidates, positive weight 8, τ = 0.2), trained on labels of the final intent
  predictor's top-64 on its own training scenes; the choice is the scorer's argmax among the
  candidates the gate keeps (the ungated argmax when it keeps none).
- ``cross-fit``: candidate pools from intent predictors trained without the pool's scene
  (``--folds``, :func:`trajmem_models.protocol.cross_fit`), ``--train-candidates`` of each
  top-K labelled, drawn one per rank stratum (GTRS's vocabulary dropout: every rank from 1 to K
  is seen); a per-candidate scorer (``single-head`` layout, the retrieval cosine as an input,
  per-metric BCE plus an imitation head trained towards ``softmax(−L2 / 1 m)`` to the logged
  future) and a per-candidate gate (so a candidate's score is the same in a 10-set and a
  300-set), unbiased (positive weight 1) and kept at its best validation log-loss, then
  Platt-scaled on validation (a second gate on NC + DAC failures, the same way); the decision
  the fused score ``Σ w_m log p̂_m +
  λ log softmax(cos / T)`` (:func:`trajmem.gating.fuse_scores`) with ``w``, ``λ``, ``T`` and τ
  chosen on validation, the lowest failure probability when the gate rejects every candidate.

Test: every ``--stride``-th eligible time of the test scenes; the full planner of both
recipes at K = 1, 10, 50, 100, 200, 300 **scored on sets of that size** (the top-K of the
search, each scored anew), the oracle-best at each K, the intent predictor's top-1 and the
ablations (scorer without gate, gate without scorer, the NC + DAC gate), constant-velocity and
medoid queries into the same selection (what intent adds, apart from what selection adds;
``--producer-scenes N`` keeps those rows to a balanced share of the test scenes);
95 % bootstrap intervals over scenes and **paired** intervals of the differences
(:func:`trajmem_models.protocol.paired_difference`).
With ``--roads`` every split drives on procedural roads of its own (``trajmem_models.sim.roads``:
training, validation and test road seeds; the memory from the training roads), so the test is
on **new roads**; ``--same-roads-test N`` adds N held-out traffic scenes on the training roads
(a second table). The chosen planner (final intent predictor, scene encoder, both cross-fit
recipes' fused scorer, Platt-scaled gate and τ: ``trajmem_models.scorer.fused``) is saved under
the checkpoint directory's ``planner/``; ``--closed-loop N`` then drives N episodes per
environment (test traffic seeds, on test roads with ``--roads``) with it — constant-velocity
retrieval, intent@1, the full planner and (beyond the paper) the full planner behind the safety
filter with the brake fallback — against IDM/MOBIL, replanning every ``--replan`` seconds.
Writes ``benchmarks/results/bench_selection.json`` (the command, commit, seeds, versions, every
validation grid) and ``results/selection_pdms_vs_k.png``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path
from stages import selection as sel
from stages.scenes import Labeller, closed_loop_episodes, make_splits, memory_encoder, windows

import trajmem

KS = sel.KS
#: the closed-loop figures printed
CL_SHOWN = ("collisions_per_km", "collided", "offroad_s", "completion", "route_completion")


def on_roads(seeds: dict[tuple[str, str], list[int]], envs: list[str], same_roads: int) -> dict:
    """Procedural roads for the splits of ``seeds``: the i-th scene of each split on the i-th
    road of that split (training, validation, test roads: the test on new roads); with
    ``same_roads``, that many more test scenes in all (``"test-same-roads"``): the held-out
    traffic on the training roads."""
    from trajmem_models.sim.roads import road_seeds

    out: dict[tuple[str, str], list] = {}
    per_env = -(-same_roads // len(envs))
    for env in envs:
        for w in ("train", "validation", "test"):
            out[(env, w)] = list(zip(seeds[(env, w)], road_seeds(w, len(seeds[(env, w)]))))
        if same_roads:
            tr = [r for _, r in out[(env, "train")]]
            out[(env, "test-same-roads")] = [
                (s, tr[i % len(tr)]) for i, s in enumerate(seeds[(env, "test")][:per_env])
            ]
    return out


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=2000, help="training scenes in all (split over the envs)")
    ap.add_argument("--validation", type=int, default=300, help="validation scenes in all")
    ap.add_argument("--test", type=int, default=600, help="test scenes in all")
    ap.add_argument("--test-seeds", type=int, default=1, metavar="START", help="test seeds from START on")
    ap.add_argument("--producer-scenes", type=int, default=None, metavar="N",
                    help="constant-velocity and medoid rows on the first N/envs test scenes of "
                         "each environment (default: all; they cost 2/3 of the test labels)")  # fmt: skip
    ap.add_argument("--roads", action="store_true",
                    help="procedural roads: train, validation and test scenes each on roads of their own "
                         "split (the test on new roads); the memory from the training roads")  # fmt: skip
    ap.add_argument(
        "--same-roads-test",
        type=int,
        default=0,
        metavar="N",
        help="with --roads, N more test scenes: held-out traffic on the training roads",
    )
    ap.add_argument(
        "--closed-loop",
        type=int,
        default=0,
        metavar="N",
        help="N closed-loop episodes per environment (test seeds; on test roads with --roads)",
    )
    ap.add_argument(
        "--replan", type=float, nargs="+", default=[0.1], help="closed-loop replanning periods (s)"
    )
    ap.add_argument("--closed-loop-envs", nargs="+", default=None, metavar="ENV")
    ap.add_argument("--closed-loop-duration", type=float, default=20.0)
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--stride", type=int, default=20, help="evaluate every STRIDE-th eligible time")
    ap.add_argument("--label-stride", type=int, default=20, help="label every N-th training time")
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--folds", type=int, default=2, help="cross-fitting folds of the training scenes")
    ap.add_argument("--train-candidates", type=int, default=64, help="labelled candidates per pool")
    ap.add_argument("--epochs", type=int, default=4, help="intent predictor epochs")
    ap.add_argument("--selection-steps", type=int, default=None, help="scorer/gate steps (default: epochs)")
    ap.add_argument("--keys", choices=("stage1", "fourier"), default="stage1", help="memory keys")
    ap.add_argument("--stage1-epochs", type=int, default=30)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--checkpoints", default=None, help="default: $TRAJMEM_CACHE/selection/<run>")
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem.cache import cache_dir
    from trajmem_models.sim import ENVS, split_seeds

    a = parse(argv)
    torch.manual_seed(42)
    timer = sel.Timer()
    if a.same_roads_test and not a.roads:
        raise SystemExit("--same-roads-test needs --roads")
    envs = sorted(ENVS)
    held_out = ("test", "test-same-roads") if a.same_roads_test else ("test",)
    with timer("scenes"):  # three splits by seed (and by road seed with --roads)
        seeds: dict = split_seeds(a.train, a.test, envs, n_validation=a.validation, test_start=a.test_seeds)
        if a.roads:
            seeds = on_roads(seeds, envs, a.same_roads_test)
        split, paths, skipped = make_splits(seeds, ("train", "validation", *held_out), a.duration, a.workers)
    print({w: len(v) for w, v in split.items()}, f"scenes ({timer.seconds['scenes']:.0f} s)", flush=True)
    label = Labeller(paths, a.workers)
    ckpt = (
        Path(a.checkpoints)
        if a.checkpoints
        else cache_dir("selection", f"{a.train}x{a.validation}-{a.keys}" + ("-roads" if a.roads else ""))
    )
    tr_w = windows(split["train"], 1)
    enc, stage1_info = memory_encoder(a, tr_w, ckpt / "stage1")
    logs = np.concatenate([[sc.name] * len(t) for sc, t, _ in tr_w])
    fut = np.concatenate([w.future for _, _, w in tr_w])
    mem = trajmem.TrajectoryMemory.build(fut, enc, metadata={"log": logs}, progress=False)
    K = min(a.k, len(mem) - int(np.unique(logs, return_counts=True)[1].max()))  # after own-log exclusion
    ks = (*(k for k in KS if k < K), K)  # the headline K is the last point
    fitter = sel.IntentFitter(tr_w, enc, logs, a.epochs)
    with timer("intent"):  # the final predictor, on every training scene
        pred, vec, intent_info = fitter.fit(sorted(set(logs)))
    pools = sel.Pools(mem, (pred, vec), label, K)
    with timer("training_pools"):
        paper_items, cf_items = sel.training_pools(
            pools, fitter, windows(split["train"], a.label_stride), a.folds, a.train_candidates
        )
    with timer("selection_training"):
        models = sel.train_models(paper_items, cf_items, fitter.vcfg.width, a.selection_steps)
    del paper_items, cf_items
    with timer("validation"):  # every choice
        val = pools.evaluated(split["validation"], a.stride)
        choices = sel.choose(val, sel.predictions(val, K, models))
    c = choices
    print(
        f"validation: fusion {c.fusion.setting} ({c.fusion.score:.4f}), tau {c.tau.setting} "
        f"({c.tau.score:.4f}), nc+dac tau {c.tau_nd.setting} ({c.tau_nd.score:.4f}), ECE {c.ece}",
        flush=True,
    )
    if c.geometry is not None:
        g = c.geometry
        print(f"validation, with geometry: fusion {g.fusion.setting} ({g.fusion.score:.4f}), "
              f"tau {g.tau.setting} ({g.tau.score:.4f})", flush=True)  # fmt: skip
    planner_dir = sel.save_planner(ckpt / "planner", pred, vec, models, choices)
    print(f"the chosen planner: {planner_dir}", flush=True)
    producers = {"constant velocity": trajmem.ConstantVelocityProducer(enc),
                 "medoid query": trajmem.MedoidProducer(mem)}  # fmt: skip
    results = {}
    for w in held_out:  # each once
        with timer(w):
            test = pools.evaluated(split[w], a.stride)
            their = sel.balanced(split[w], a.producer_scenes)
            ece_before = dict(choices.ece)
            rows = sel.test_rows(pools, test, ks, models, choices, producers, their, a.stride)
            if w != "test":  # the test ECEs of the main split stay; this split's get its name
                choices.ece = ece_before | {f"{k}, {w}": v for k, v in choices.ece.items() if "test" in k}
        table = sel.table(rows)
        where = {"test": "new roads", "test-same-roads": "training roads"}[w] if a.roads else "named roads"
        n_sc, n_t = len(set(rows.scene_of)), len(rows.scene_of)
        print(f"\n{w} ({where}): {n_sc} scenes, {n_t} scene times, K = {K}; "
              f"constant velocity and medoid on {len(their)} of them")  # fmt: skip
        print_table(table, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP"])
        diffs = sel.differences(rows, ks, tuple(producers))
        print_table(sel.difference_table(diffs), ["difference (paired, PDMS points)", "mean", "95% CI"])
        results[w] = (rows, table, diffs, their)
    rows, table, diffs, their = results["test"]
    closed: list[dict] = []
    strips: dict[str, str] = {}
    if a.closed_loop:
        from stages.sim_planner import drive_all, plot_collisions, with_intervals

        with timer("closed_loop"):
            episodes = closed_loop_episodes(a.closed_loop_envs or envs, a.closed_loop, a.roads, a.test_seeds)
            learned = sel.drivers(pred, vec, mem, enc, K, models, choices)
            full = next(d for n, d in learned.items() if "full planner, K" in n)
            strip_dir = (Path(a.out).parent if a.out else RESULTS) / "selection_closed_loop"
            strip_dir.mkdir(parents=True, exist_ok=True)
            closed, strips = drive_all(
                learned, episodes, a.closed_loop_duration, tuple(a.replan), strip_dir, full
            )
        print_table([with_intervals(r) for r in closed], ["env", "driver", "episodes", *CL_SHOWN])
        plot_collisions(closed, Path(a.out).with_suffix(".collisions.png") if a.out else
                        RESULTS / "selection_closed_loop_collisions.png")  # fmt: skip
    out = Path(a.out) if a.out else None
    plot = sel.plot_k_curve(ks, rows, out.with_suffix(".png") if out else RESULTS / "selection_pdms_vs_k.png")
    rel = sel.plot_reliability(  # validation scene times
        choices.reliability,
        out.with_suffix(".reliability.png") if out else RESULTS / "selection_gate_reliability.png",
    )
    payload = {
        "config": vars(a),
        "seeds": {f"{e}/{w}": s for (e, w), s in seeds.items()},
        "skipped_scenes": skipped,
        "k": K,
        "roads": "procedural: train / validation / test roads" if a.roads else "the environments' own",
        "test": table,
        "differences": {n: d if isinstance(d, float) else d.as_dict() for n, d in diffs.items()},
        **{f"{w} table": results[w][1] for w in held_out if w != "test"},
        **{
            f"{w} differences": {
                n: d if isinstance(d, float) else d.as_dict() for n, d in results[w][2].items()
            }
            for w in held_out
            if w != "test"
        },  # fmt: skip
        "closed_loop": closed,
        "closed_loop_strips": strips,
        "planner": str(planner_dir),
        "validation": choices.as_dict(),
        "ece": choices.ece,
        "training": {"stage1": stage1_info, "intent": intent_info, "folds": fitter.infos, **models.info},
        "timing_s": timer.total(),
        "plot": str(plot) if plot else None,
        "reliability_plot": str(rel) if rel else None,
    }
    path = write_json("bench_selection", payload, a.out)
    keep = ("config", "k", "roads", "test", "differences", "ece", "timing_s", "closed_loop",
            *(k for k in payload if k.startswith("test-")))  # fmt: skip
    headline = {k: payload[k] for k in keep}
    headline["validation"] = {k: v["chosen"] for k, v in payload["validation"].items() if "chosen" in v}
    headline["test_scenes"], headline["test_scene_times"] = len(set(rows.scene_of)), len(rows.scene_of)
    headline["producer_test_scenes"] = len(their)
    write_json("bench_selection.headline", headline, str(path.with_name(path.stem + ".headline.json")))
    label.close()
    return payload


if __name__ == "__main__":
    main()
