"""The retrieval planner and the paper's ablations on simulated scenes with scale (highway-env),
open loop (NAVSIM's protocol) and closed loop, and what transfers to real nuScenes logs.

    python benchmarks/bench_sim_planner.py                       # 2,000 train / 300 test scenes
    python benchmarks/bench_sim_planner.py --train 200 --test 40 --closed-loop 2   # a quick look

Scenes: ``trajmem_models.sim`` (highway, merge, roundabout, intersection; seeds split by
``split_of``), cached in ``$TRAJMEM_CACHE/sim`` (made in two processes). Memory: the ego
futures of the training scenes (every eligible time, 2 s history, 4 s future), keyed by a small
Stage-1 trajectory encoder trained on them (``--keys stage1``, the default; ``--keys fourier``
for the untrained Fourier keys), with each row's initial speed as metadata (``speed0``); the
real windows and the nuPlan vocabulary of ``--data`` as further memories to compare. Intent
predictors: one on history + command only, and the paper's, on scene tokens as well: the vector
scene encoder (agents and lanes; :mod:`trajmem_models.vector_scene`) trained end to end with
it. Scorer and gate: on the tokens of that trained encoder, trained on the built-in evaluator's
labels of the candidates the scene-token predictor itself retrieves on the training scenes (as
the paper does), every ``--label-stride``-th time; the gate's checkpoint is chosen by recall
plus specificity of DAC failures on validation. Evaluation: every ``--stride``-th eligible time
of the held-out scenes; 95 % bootstrap intervals over scenes (1,000 resamples, seed 42). Rows:
medoid query, constant velocity K = 1, both intent predictors at K = 1, scorer without gate,
gate without scorer, the full planner (and with a speed window ``where={"speed0": (v − 2, v +
2)}``), the K sweep, the other memories, the oracle-best candidate, the logged driver; minADE@1
of the chosen trajectory. NAVSIM's own scorer labels the candidates of ``--navsim`` held-out
scene times too (agreement with the built-in one). The same models then run on the seven real
nuScenes scenes of ``--data``. ``--roads``: procedural roads (``trajmem_models.sim.roads``)
— every training scene on a training road of its own, the memory from those only, and every
table twice: the held-out traffic on the training roads (*same roads, new traffic*) and on test
roads (*new roads*). Beyond the paper, a row of its own: the full planner whose gate also
rejects candidates the safety filter finds colliding with constant-velocity forecasts of the
agents (``trajmem_models.safety``). Closed loop (``--closed-loop`` episodes per environment,
on new roads with ``--roads``): constant-velocity retrieval, the scene-token intent predictor
at K = 1, the full planner at ``--closed-loop-k`` (the paper's 300) and the same with the
safety filter, each replanning every ``--replan`` seconds, against highway-env's IDM/MOBIL at
the same control periods and at its native 0.1 s; 95 % intervals over episodes (collisions per
km as a ratio of sums), a plot of collisions per km, the driving command from the ego's route
(``trajmem_models.sim.route``: the rule the training windows use too), and an image strip of
one full-planner episode per environment. Labels are computed in two processes. Every trained
model is saved under ``--checkpoints`` (default
``$TRAJMEM_CACHE/sim_planner/<train>x<test>-<keys>[-roads]``): ``stage1`` (reused when its recipe
and training set match), ``vector-encoder``, ``intent-history``, ``intent-scene``, ``scorer``,
``gate``. Writes ``benchmarks/results/bench_sim_planner.json``, a plot of PDMS against K, a plot
of closed-loop collisions per km and the strips.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, vendor_on_path, write_json  # the script folder is on sys.path
from stages import sim_planner as sp
from stages.scenes import Labeller, closed_loop_episodes, make_splits, memory_encoder, windows

ROOT = Path(__file__).resolve().parents[2] / "shared"
KS = sp.KS


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=2000, help="training scenes in all (split over the envs)")
    ap.add_argument("--test", type=int, default=300, help="held-out scenes in all")
    ap.add_argument(
        "--test-seeds", type=int, default=1, metavar="START", help="held-out seeds from START on (split_of's)"
    )
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--stride", type=int, default=20, help="evaluate every STRIDE-th eligible time")
    ap.add_argument("--label-stride", type=int, default=20, help="label every N-th training time")
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--keys", choices=("stage1", "fourier"), default="stage1", help="memory keys")
    ap.add_argument("--stage1-epochs", type=int, default=30, help="Stage-1 epochs on the training futures")
    ap.add_argument("--checkpoints", default=None, help="default: $TRAJMEM_CACHE/sim_planner/<run>")
    ap.add_argument(
        "--reuse", action="store_true", help="evaluate the models saved in --checkpoints (no training)"
    )
    ap.add_argument("--closed-loop", type=int, default=8, help="episodes per environment and driver")
    ap.add_argument(
        "--closed-loop-k", type=int, default=300, help="the full planner's K in closed loop (the paper's)"
    )
    ap.add_argument(
        "--replan", type=float, nargs="+", default=[0.5], help="closed-loop replanning periods (s)"
    )
    ap.add_argument(
        "--closed-loop-drivers",
        nargs="+",
        default=None,
        metavar="NAME",
        help="only the learned closed-loop drivers whose name contains one of these (e.g. 'full planner'); "
        "IDM/MOBIL always drives",
    )
    ap.add_argument(
        "--closed-loop-envs",
        nargs="+",
        default=None,
        metavar="ENV",
        help="closed loop in these environments only (the same episodes as in a run over all)",
    )
    roads = (
        "procedural roads: every training scene on a training road of its own; held-out rows on the "
        "training roads (new traffic) and on test roads (new roads); closed loop on new roads"
    )
    ap.add_argument("--roads", action="store_true", help=roads)
    ap.add_argument(
        "--closed-loop-only",
        action="store_true",
        help="with --reuse: only the closed loop of the saved models",
    )
    ap.add_argument("--navsim", type=int, default=40, help="held-out scene times NAVSIM's scorer labels too")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="labelling processes")
    ap.add_argument("--data", default=str(ROOT / "data"), help="real data: windows, vocabulary, nuScenes")
    ap.add_argument("--vendor", default=str(ROOT / "vendor"), help="NAVSIM's sources")
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


#: What each held-out set is, with procedural roads.
HELD_OUT = {"test": "same roads, new traffic", "test-new-roads": "new roads"}


def on_roads(seeds: dict[tuple[str, str], list[int]], envs: list[str]) -> dict[tuple[str, str], list]:
    """Procedural roads for the splits of ``seeds``: the i-th training scene of an environment
    on its i-th training road; the held-out traffic on the training roads (``"test"``: same
    roads, new traffic) and on the test roads (``"test-new-roads"``), the i-th on the i-th."""
    from trajmem_models.sim.roads import road_seeds

    out: dict[tuple[str, str], list] = {}
    for env in envs:
        tr, te = seeds[(env, "train")], seeds[(env, "test")]
        train_roads, test_roads = road_seeds("train", len(tr)), road_seeds("test", len(te))
        out[(env, "train")] = list(zip(tr, train_roads))
        out[(env, "test")] = [(s, train_roads[i % len(train_roads)]) for i, s in enumerate(te)]
        out[(env, "test-new-roads")] = list(zip(te, test_roads))
    return out


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem.cache import cache_dir
    from trajmem_models.sim import ENVS, split_seeds

    a = parse(argv)
    torch.manual_seed(42)
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    envs = sorted(ENVS)
    seeds: dict = split_seeds(a.train, a.test, envs, test_start=a.test_seeds)
    held_out = ("test",)
    if a.roads:
        seeds, held_out = on_roads(seeds, envs), ("test", "test-new-roads")
    split, paths, _ = make_splits(seeds, ("train", *held_out), a.duration, a.workers)
    train, test = split["train"], split["test"]
    env_of = {sc.name: sc.meta["env"] for w in ("train", *held_out) for sc in split[w]}
    timing["scenes"] = time.perf_counter() - t_start
    print(f"{len(train)} training and {len(test)} held-out scenes ({timing['scenes']:.0f} s)", flush=True)
    run = f"{a.train}x{a.test}-{a.keys}" + ("-roads" if a.roads else "")
    ckpt = Path(a.checkpoints) if a.checkpoints else cache_dir("sim_planner", run)
    tr_w = windows(train, 1)
    t0 = time.perf_counter()
    enc, stage1_info = memory_encoder(a, tr_w, ckpt / "stage1")
    timing["stage1"] = time.perf_counter() - t0
    data = Path(a.data)
    mems = sp.build_memories(tr_w, enc, a.k, data)
    reuse = a.reuse and sp.reusable(ckpt)
    if a.reuse and not reuse:
        print(f"--reuse: no complete set of models in {ckpt}; training them", flush=True)
    models = sp.load_intent(ckpt, enc) if reuse else sp.train_intent_models(tr_w, enc, a.epochs, timing)
    r = sp.Retrieval(mems, models.vec, models.pred, Labeller(paths, a.workers))
    lab_w = windows(train, a.label_stride)
    if reuse:
        sp.load_selection(models, r, lab_w, ckpt)
    else:
        sp.train_selection(models, r, lab_w, ckpt, timing)
    # -- held-out evaluation: the test split (same roads, new traffic) and, with --roads, new roads
    rng = np.random.default_rng(42)  # the bootstrap of every table, in order
    cols = ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP", "minADE@1", "scenes"]
    all_tables: dict[str, dict] = {}
    gate_stats: dict[str, dict] = {}
    t0 = time.perf_counter()
    lab_te: list = []
    for w in held_out if not (reuse and a.closed_loop_only) else ():
        lab = r.with_labels(r.retrieve(windows(split[w], a.stride), mems.k, exclude_own=False))
        rows = sp.Rows(env_of)
        sp.planner_rows(lab, rows, r, models)
        if w == "test":
            lab_te = lab
        what = HELD_OUT[w] if a.roads else "held-out scenes"
        for key, (fell, kept, n) in rows.gate_stats.items():
            print(f"{what}: gate at {key}: every candidate rejected at {fell / max(n, 1):.1%} of times, "
                  f"{kept / max(n, 1):.1%} of candidates kept")  # fmt: skip
        gate_stats[w] = {k: {"fell_back": g[0] / max(g[2], 1), "kept": g[1] / max(g[2], 1)}
                         for k, g in rows.gate_stats.items()}  # fmt: skip
        print(f"\n{what}, every {a.stride}-th time, K = {mems.k}")
        tables_w = {}
        for env in [None, *envs]:
            print(f"\n{what}: {env or 'pooled'}")
            tables_w[env or "pooled"] = sp.table(rows, rng, env)
            print_table(tables_w[env or "pooled"], cols)
        all_tables[w] = tables_w
    timing["evaluation"] = time.perf_counter() - t0
    tables = all_tables.get("test", {})
    navsim = None
    if (
        a.navsim and lab_te and (Path(a.vendor) / "navsim").is_dir()
    ):  # NAVSIM's own scorer on simulated scenes
        vendor_on_path(Path(a.vendor))
        navsim = sp.navsim_agreement(lab_te, a.navsim)
        print(
            f"\nNAVSIM's scorer vs the built-in one on {navsim['candidates']} simulated candidates: {navsim}"
        )
    transfer = None
    if lab_te and (data / "scenes_nuscenes_mini").is_dir():  # the seven real nuScenes scenes
        t0 = time.perf_counter()
        transfer = sp.transfer(r, models, data, a.workers, rng)
        timing["transfer"] = time.perf_counter() - t0
        print("\nthe same models on the seven nuScenes scenes (every 10th eligible time)")
        print_table(transfer, cols)
    r.label.pool.shutdown()
    plot = sp.plot_k(tables, envs, RESULTS / "sim_planner_pdms_vs_k.png") if tables else None
    cl_rows, strips, cl_plot = [], {}, None
    if a.closed_loop:
        t0 = time.perf_counter()
        episodes = closed_loop_episodes(envs, a.closed_loop, a.roads, a.test_seeds)
        if a.closed_loop_envs:
            unknown = sorted(set(a.closed_loop_envs) - set(envs))
            if unknown:
                raise SystemExit(f"--closed-loop-envs: unknown environment(s) {unknown}; the envs are {envs}")
            episodes = [e for e in episodes if e[0] in a.closed_loop_envs]
        cl_rows, strips = sp.closed_loop(
            models, r, episodes, a.duration, tuple(a.replan), a.closed_loop_k, RESULTS, a.closed_loop_drivers
        )
        timing["closed_loop"] = time.perf_counter() - t0
        print(
            f"\nclosed loop ({'new roads' if a.roads else 'held-out traffic'}; 95 % intervals over episodes)"
        )
        print_table([sp.with_intervals(row) for row in cl_rows],
                    ["env", "driver", "episodes", *sp.CL_FIGURES, "commands_lsr"])  # fmt: skip
        cl_plot = sp.plot_collisions(cl_rows, RESULTS / "sim_closed_loop_collisions.png")
    payload = {
        "tables": tables,
        "tables_new_roads": all_tables.get("test-new-roads"),
        "roads": a.roads,
        "closed_loop_plot": None if cl_plot is None else str(cl_plot),
        "transfer_nuscenes": transfer,
        "navsim_agreement": navsim,
        "closed_loop": cl_rows,
        "closed_loop_strips": strips,
        "train_scenes": len(train),
        "test_scenes": len(test),
        "memory": len(mems.mem),
        "keys": a.keys,
        "stage1": stage1_info,
        "checkpoints": str(ckpt),
        "intent": models.info["intent"],
        "intent_history_only": models.info["intent_history_only"],
        "reused_models": reuse,
        "scorer": models.info["scorer"],
        "gate": models.info["gate"],
        "gate_tau_validation": {"tau": models.tau, "curve": {str(k): v for k, v in models.tau_curve.items()}},
        "gate_stats": gate_stats,
        "label_throughput": r.label.n / max(r.label.seconds, 1e-9),
        "timing_s": timing,
        "plot": None if plot is None else str(plot),
        "seconds": time.perf_counter() - t_start,
        "args": vars(a),
    }
    write_json("bench_sim_planner", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
