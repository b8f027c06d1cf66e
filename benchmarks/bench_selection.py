"""The selection stage under a protocol that cannot be tuned on the test set: the K-curve of
the full planner on simulated scenes (highway-env), every choice made on validation scenes.

    python benchmarks/bench_selection.py                               # 2,000 / 300 / 600 scenes
    python benchmarks/bench_selection.py --train 48 --validation 16 --test 16 --keys fourier \\
        --epochs 1 --stage1-epochs 1 --duration 6                     # a quick look (~1 min)
    python benchmarks/bench_selection.py --test-seeds 100000           # test scenes nobody looked at
    python benchmarks/bench_selection.py --test 1600 --producer-scenes 600  # a tighter interval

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
from stages.scenes import Labeller, make_splits, memory_encoder, windows

import trajmem

KS = sel.KS


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=2000, help="training scenes in all (split over the envs)")
    ap.add_argument("--validation", type=int, default=300, help="validation scenes in all")
    ap.add_argument("--test", type=int, default=600, help="test scenes in all")
    ap.add_argument("--test-seeds", type=int, default=1, metavar="START", help="test seeds from START on")
    ap.add_argument("--producer-scenes", type=int, default=None, metavar="N",
                    help="constant-velocity and medoid rows on the first N/envs test scenes of "
                         "each environment (default: all; they cost 2/3 of the test labels)")  # fmt: skip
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
    with timer("scenes"):  # three splits by seed
        seeds = split_seeds(a.train, a.test, sorted(ENVS), n_validation=a.validation, test_start=a.test_seeds)
        split, paths, skipped = make_splits(seeds, ("train", "validation", "test"), a.duration, a.workers)
    print({w: len(v) for w, v in split.items()}, f"scenes ({timer.seconds['scenes']:.0f} s)", flush=True)
    label = Labeller(paths, a.workers)
    ckpt = (
        Path(a.checkpoints) if a.checkpoints else cache_dir("selection", f"{a.train}x{a.validation}-{a.keys}")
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
    with timer("test"):  # once
        test = pools.evaluated(split["test"], a.stride)
        producers = {"constant velocity": trajmem.ConstantVelocityProducer(enc),
                     "medoid query": trajmem.MedoidProducer(mem)}  # fmt: skip
        their = sel.balanced(split["test"], a.producer_scenes)
        rows = sel.test_rows(pools, test, ks, models, choices, producers, their, a.stride)
    table = sel.table(rows)
    print(f"\ntest: {len(set(rows.scene_of))} scenes, {len(rows.scene_of)} scene times, K = {K}; "
          f"constant velocity and medoid on {len(their)} of them")  # fmt: skip
    print_table(table, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP"])
    diffs = sel.differences(rows, ks, tuple(producers))
    print_table(sel.difference_table(diffs), ["difference (paired, PDMS points)", "mean", "95% CI"])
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
        "test": table,
        "differences": {n: d if isinstance(d, float) else d.as_dict() for n, d in diffs.items()},
        "validation": choices.as_dict(),
        "ece": choices.ece,
        "training": {"stage1": stage1_info, "intent": intent_info, "folds": fitter.infos, **models.info},
        "timing_s": timer.total(),
        "plot": str(plot) if plot else None,
        "reliability_plot": str(rel) if rel else None,
    }
    path = write_json("bench_selection", payload, a.out)
    headline = {k: payload[k] for k in ("config", "k", "test", "differences", "ece", "timing_s")}
    headline["validation"] = {k: v["chosen"] for k, v in payload["validation"].items() if "chosen" in v}
    headline["test_scenes"], headline["test_scene_times"] = len(set(rows.scene_of)), len(rows.scene_of)
    headline["producer_test_scenes"] = len(their)
    write_json("bench_selection.headline", headline, str(path.with_name(path.stem + ".headline.json")))
    label.close()
    return payload


if __name__ == "__main__":
    main()
