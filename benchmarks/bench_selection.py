"""The selection stage under a protocol that cannot be tuned on the test set: the K-curve of
the full planner on simulated scenes (highway-env), every choice made on validation scenes.

    python benchmarks/bench_selection.py                               # 2,000 / 300 / 600 scenes
    python benchmarks/bench_selection.py --train 48 --validation 16 --test 16 --keys fourier \\
        --epochs 1 --stage1-epochs 1 --duration 6                     # a quick look (~1 min)
    python benchmarks/bench_selection.py --test-seeds 100000           # test scenes nobody looked at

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
medoid queries into the same selection (what intent adds, apart from what selection adds);
95 % bootstrap intervals over scenes and **paired** intervals of the differences
(:func:`trajmem_models.protocol.paired_difference`).
Writes ``benchmarks/results/bench_selection.json`` (the command, commit, seeds, versions, every
validation grid) and ``results/selection_pdms_vs_k.png``.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path
from bench_sim_planner import SUB, Labeller, _gen, memory_encoder

import trajmem

KS = (1, 10, 50, 100, 200, 300)
PAPER_TAU = 0.2
TAUS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0)
LAMBDAS = (0.0, 0.1, 0.3, 1.0, 3.0)
TEMPERATURES = (0.01, 0.03, 0.1)
WEIGHTS = (  # metric weights of the fused score (PDMS's structure: NC, DAC gate; EP, TTC, C add)
    {"pdms": 1.0},
    {"nc": 1.0, "dac": 1.0, "pdms": 1.0},
    {"nc": 2.0, "dac": 2.0, "ttc": 0.5, "ep": 0.5, "pdms": 1.0},
    {"pdms": 1.0, "imitation": 0.3},  # with the imitation head (Hydra-MDP, GTRS)
    {"pdms": 1.0, "imitation": 1.0},
    {"nc": 1.0, "dac": 1.0, "pdms": 1.0, "imitation": 0.3},
)


def strata(k: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """``min(m, k)`` sorted ranks of ``0..k-1``, one drawn from each of ``m`` equal strata."""
    if m >= k:
        return np.arange(k)
    edges = np.linspace(0, k, m + 1).astype(int)
    return np.array([rng.integers(lo, hi) for lo, hi in zip(edges[:-1], edges[1:])])


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem.result import SearchResult
    from trajmem_models.calibration import PlattScaling, expected_calibration_error
    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.labels import load_scene
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.protocol import (
        bootstrap_interval,
        choose_on_validation,
        cross_fit,
        cross_fit_folds,
        paired_difference,
    )
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionContext,
        SelectionData,
        SelectionTrainConfig,
        failures,
        imitation_distances,
        train_gate,
        train_scorer,
    )
    from trajmem_models.scorer.training import GATE_TRAIN
    from trajmem_models.sim import ENVS, split_seeds
    from trajmem_models.training import IntentSamples, IntentTrainConfig, VectorScenes, train_intent
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=2000, help="training scenes in all (split over the envs)")
    ap.add_argument("--validation", type=int, default=300, help="validation scenes in all")
    ap.add_argument("--test", type=int, default=600, help="test scenes in all")
    ap.add_argument("--test-seeds", type=int, default=1, metavar="START", help="test seeds from START on")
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
    a = ap.parse_args(argv)
    torch.manual_seed(42)
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    envs = sorted(ENVS)
    # -- scenes: three splits by seed --------------------------------------------------------------
    seeds = split_seeds(a.train, a.test, envs, n_validation=a.validation, test_start=a.test_seeds)
    splits = ("train", "validation", "test")
    jobs = [
        (env, seeds[(env, w)][i :: a.workers], a.duration)
        for env in envs
        for w in splits
        for i in range(a.workers)
    ]
    with ProcessPoolExecutor(a.workers) as pool:
        paths = [p for part in pool.map(_gen, jobs) for p in part]
    scenes = {sc.name: sc for sc in map(load_scene, paths)}
    split = {w: [scenes[f"{env}-{s:06d}"] for env in envs for s in seeds[(env, w)]] for w in splits}
    timing["scenes"] = time.perf_counter() - t_start
    print({w: len(v) for w, v in split.items()}, f"scenes ({timing['scenes']:.0f} s)", flush=True)
    label = Labeller({sc.name: p for sc, p in zip(scenes.values(), paths)}, a.workers)

    def windows(scene_list, stride):
        return [(sc, t, SceneWindows(sc, t)) for sc in scene_list if len(t := sc.eligible_times()[::stride])]

    from trajmem.cache import cache_dir

    run = f"{a.train}x{a.validation}-{a.keys}"
    ckpt = Path(a.checkpoints) if a.checkpoints else cache_dir("selection", run)
    tr_w = windows(split["train"], 1)
    fut = np.concatenate([w.future for _, _, w in tr_w])
    enc, stage1_info = memory_encoder(a, tr_w, ckpt / "stage1")
    logs = np.concatenate([[sc.name] * len(t) for sc, t, _ in tr_w])
    mem = trajmem.TrajectoryMemory.build(fut, enc, metadata={"log": logs}, progress=False)
    K = min(a.k, len(mem) - int(np.unique(logs, return_counts=True)[1].max()))  # after own-log exclusion
    ks = (*(k for k in KS if k < K), K)  # the headline K is the last point
    # -- intent predictors: the final one on every training scene, one per fold without it --------
    vcfg = VectorSceneConfig(width=64, max_agents=16, max_lanes=24)
    feat = VectorSceneEncoder(vcfg)
    feats = [feat.featurize(sc, t) for sc, t, _ in tr_w]
    agents = np.concatenate([f[0].numpy() for f in feats])
    lanes = np.concatenate([f[1].numpy() for f in feats])
    samples = IntentSamples(
        ids=[str(i) for i in range(len(fut))],
        history=np.concatenate([w.history for _, _, w in tr_w]),
        command=np.concatenate([w.command for _, _, w in tr_w]),
        future=fut,
    )
    icfg = IntentConfig.small(latent_dim=enc.latent_dim, scene_dim=vcfg.width, width=64, depth=2, heads=4)
    itc = IntentTrainConfig(lr=1e-3, epochs=a.epochs, batch_size=64, keep="best", amp="off")

    def fit_intent(names):
        """An intent predictor (+ its vector scene encoder, end to end) on the windows of ``names``."""
        keep = np.isin(logs, list(names))
        rows = np.flatnonzero(keep)
        rng = np.random.default_rng(42)
        val_scenes = set(rng.permutation(sorted(set(logs[rows])))[: max(1, len(set(logs[rows])) // 20)])
        is_val = np.isin(logs[rows], list(val_scenes))
        torch.manual_seed(42)
        vec = VectorSceneEncoder(vcfg)
        ir = train_intent(
            samples,
            rows[~is_val],
            rows[is_val],
            config=icfg,
            trajectory_encoder=enc,
            vector_scenes=VectorScenes(vec, agents, lanes),
            train_config=itc,
            progress=True,
        )
        vec.eval()
        return ir.predictor, vec, ir.summary()

    t0 = time.perf_counter()
    pred, vec, intent_info = fit_intent(sorted(set(logs)))
    timing["intent"] = time.perf_counter() - t0

    def tokens(v, sc, times):
        with torch.no_grad():
            return v.tokens(v.featurize(sc, times)).numpy()

    def retrieve(model, sc, times, w, k, exclude_own):
        p, v = model
        q = p.produce(IntentBatch(history=w.history, command=w.command, scene=tokens(v, sc, times)))
        excl = {"log": np.array([sc.name] * len(times))} if exclude_own else None
        return mem.search(q, k, exclude=excl)

    def item(sc, times, w, res, cand=None):
        """A labelled candidate set: the search result (or its candidates ``cand``) and context."""
        if cand is not None:
            res = SearchResult(
                ids=res.ids[:, cand],
                scores=res.scores[:, cand],
                rows=res.rows[:, cand],
                trajectories=res.trajectories[:, cand],
                fingerprint=res.fingerprint,
            )
        return {"scene": sc, "times": times, "win": w, "tok": tokens(vec, sc, times), "res": res}

    def labelled(items):
        got = label([(p["scene"].name, p["times"], p["res"].trajectories) for p in items])
        for p, g in zip(items, got):
            p["labels"], p["human"] = g["labels"], g["human"]
        return items

    lab_w = windows(split["train"], a.label_stride)
    # paper: the final predictor's own top-64 on its training scenes
    t0 = time.perf_counter()
    k_paper = min(64, K)
    paper_items = labelled(
        [item(sc, t, w, retrieve((pred, vec), sc, t, w, k_paper, True)) for sc, t, w in lab_w]
    )
    # cross-fit: fold predictors' top-K on the scenes they did not train on, one candidate per stratum
    folds = cross_fit_folds([sc.name for sc, _, _ in lab_w], a.folds)
    by_name = {sc.name: (sc, t, w) for sc, t, w in lab_w}
    fold_info = []

    def fit_fold(names):
        p, v, info = fit_intent(names)
        fold_info.append(info)
        return p, v

    rng = np.random.default_rng(42)

    def pool(model, name):
        sc, t, w = by_name[name]
        return item(sc, t, w, retrieve(model, sc, t, w, K, True), strata(K, a.train_candidates, rng))

    cf = cross_fit(list(by_name), folds, fit_fold, pool)
    cf_items = labelled([cf[n] for n in by_name])
    timing["training_pools"] = time.perf_counter() - t0

    def sel_data(items):
        cat = np.concatenate
        data = SelectionData(
            traj=torch.as_tensor(cat([p["res"].trajectories for p in items]), dtype=torch.float32),
            labels={
                f: torch.as_tensor(cat([p["labels"][f] for p in items]), dtype=torch.float32) for f in SUB
            },
            speed=torch.as_tensor(cat([p["win"].speed for p in items])),
            command=torch.as_tensor(cat([p["win"].command for p in items])),
            scene=torch.as_tensor(cat([p["tok"] for p in items])),
            prior=torch.as_tensor(cat([p["res"].scores for p in items]), dtype=torch.float32),
        )
        data.labels["l2"] = imitation_distances(
            data.traj, torch.as_tensor(cat([p["win"].future for p in items]))
        )
        return data

    def split_items(items):  # the scorer's own checkpoint validation: a tenth, across environments
        perm = np.random.default_rng(42).permutation(len(items))
        cut = max(1, len(items) // 10)
        return sel_data([items[i] for i in perm[cut:]]), sel_data([items[i] for i in perm[:cut]])

    t0 = time.perf_counter()
    stc = SelectionTrainConfig(
        epochs=(5, 3), batch_size=32, lr=(3e-4, 6e-5), ego_lr=(1e-3, 2e-4), steps=a.selection_steps
    )
    gtc = replace(GATE_TRAIN, steps=a.selection_steps)
    tr_p, va_p = split_items(paper_items)
    sc_paper, s_paper = train_scorer(
        tr_p, va_p, cfg=ScorerConfig(scene_dim=vcfg.width, width=64, depth=2, heads=4), tc=stc, progress=False
    )
    g_paper, gi_paper = train_gate(sc_paper, tr_p, va_p, tc=gtc, progress=False)
    tr_c, va_c = split_items(cf_items)
    cfg_c = ScorerConfig(scene_dim=vcfg.width, width=64, layout="single-head", prior=True, imitation=True)
    sc_cf, s_cf = train_scorer(tr_c, va_c, cfg=cfg_c, tc=stc, progress=False)
    # unbiased (positive weight 1) and kept at its best validation log-loss: its threshold is
    # chosen later, on validation, after calibration
    unbiased = {
        "across_candidates": False,
        "pos_weight": 1.0,
        "select": "log_loss",
        "tc": gtc,
        "progress": False,
    }
    g_cf, gi_cf = train_gate(sc_cf, tr_c, va_c, **unbiased)
    g_nd, gi_nd = train_gate(sc_cf, tr_c, va_c, target="nc+dac", **unbiased)
    timing["selection_training"] = time.perf_counter() - t0
    del paper_items, cf_items, tr_p, va_p, tr_c, va_c

    # -- validation: every choice -----------------------------------------------------------------
    def evaluated(scene_list):
        return labelled(
            [
                item(sc, t, w, retrieve((pred, vec), sc, t, w, K, False))
                for sc, t, w in windows(scene_list, a.stride)
            ]
        )

    def ctx_of(p):
        w = p["win"]
        return SelectionContext(
            speed=torch.as_tensor(w.speed),
            command=torch.as_tensor(w.command),
            scene=torch.as_tensor(p["tok"]),
        )

    def head(res, kk):
        return SearchResult(
            ids=res.ids[:, :kk],
            scores=res.scores[:, :kk],
            rows=res.rows[:, :kk],
            trajectories=res.trajectories[:, :kk],
            fingerprint=res.fingerprint,
        )

    def predictions(items, kk):
        """Per item, the models' outputs on the top-``kk`` set (scored anew: the paper's models
        attend across the set)."""
        out = []
        for p in items:
            r, c = head(p["res"], kk), ctx_of(p)
            out.append(
                {
                    "res": r,
                    "paper_s": sc_paper.score(r, c),
                    "paper_fp": g_paper.failure_probability(r, c),
                    "cf_m": sc_cf.metric_probabilities(r, c),
                    "cf_fp": g_cf.failure_probability(r, c),
                    "nd_fp": g_nd.failure_probability(r, c),
                }
            )
        return out

    t0 = time.perf_counter()
    val = evaluated(split["validation"])
    pv = predictions(val, K)

    def failed(items, target):
        """The gate's positives ``(n,)`` of every labelled candidate of ``items``, flattened."""
        return np.concatenate(
            [
                failures({f: torch.as_tensor(p["labels"][f]) for f in SUB}, target).numpy().ravel()
                for p in items
            ]
        )

    fail_v = failed(val, "dac")
    raw_v = np.concatenate([o["cf_fp"].ravel() for o in pv])
    platt = PlattScaling.fit(raw_v, fail_v)
    fail_nd = failed(val, "nc+dac")
    raw_nd = np.concatenate([o["nd_fp"].ravel() for o in pv])
    platt_nd = PlattScaling.fit(raw_nd, fail_nd)
    paper_v = np.concatenate([o["paper_fp"].ravel() for o in pv])
    ece = {
        "paper gate (positive weight 8), validation": expected_calibration_error(paper_v, fail_v),
        "raw": expected_calibration_error(raw_v, fail_v),
        "platt (validation)": expected_calibration_error(platt(raw_v), fail_v),
        "nc+dac raw": expected_calibration_error(raw_nd, fail_nd),
        "nc+dac platt (validation)": expected_calibration_error(platt_nd(raw_nd), fail_nd),
    }
    reliability = {"paper gate": (paper_v, fail_v), "cross-fit gate, Platt": (platt(raw_v), fail_v)}

    def cf_choice(o, setting, fp=None):
        (w, lam, temp), tau = setting
        s = trajmem.gating.fuse_scores(o["cf_m"], w, o["res"].scores, prior_weight=lam, temperature=temp)
        return trajmem.select(
            o["res"], scores=s, failure_probability=fp, tau=tau, fallback="least_risk"
        ).index

    def mean_pdms(items, outs, choose):
        return float(
            np.mean(
                np.concatenate(
                    [p["labels"]["pdms"][np.arange(len(p["times"])), choose(o)] for p, o in zip(items, outs)]
                )
            )
        )

    fusion = choose_on_validation(
        [
            (w, lam, t)
            for w in WEIGHTS
            for lam in LAMBDAS
            for t in (TEMPERATURES if lam else TEMPERATURES[:1])
        ],
        lambda st: mean_pdms(val, pv, lambda o: cf_choice(o, (st, 1.0))),
    )
    for o in pv:
        o["cf_fp_cal"] = platt(o["cf_fp"])
        o["nd_fp_cal"] = platt_nd(o["nd_fp"])
    tau = choose_on_validation(
        TAUS, lambda t: mean_pdms(val, pv, lambda o: cf_choice(o, (fusion.setting, t), o["cf_fp_cal"]))
    )
    tau_nd = choose_on_validation(
        TAUS, lambda t: mean_pdms(val, pv, lambda o: cf_choice(o, (fusion.setting, t), o["nd_fp_cal"]))
    )
    timing["validation"] = time.perf_counter() - t0
    print(
        f"validation: fusion {fusion.setting} ({fusion.score:.4f}), tau {tau.setting} ({tau.score:.4f}), "
        f"nc+dac tau {tau_nd.setting} ({tau_nd.score:.4f}), "
        f"ECE {ece}",
        flush=True,
    )

    # -- test: once -------------------------------------------------------------------------------
    t0 = time.perf_counter()
    test = evaluated(split["test"])
    per_row: dict[str, dict[str, np.ndarray]] = {}
    scene_of = np.concatenate([[p["scene"].name] * len(p["times"]) for p in test])

    def record(name, outs, choose, items=None):
        """The metrics of the candidates ``choose`` picks from each of ``outs`` (of ``items``,
        by default the intent predictor's test sets)."""
        idx = [choose(o) for o in outs]
        per_row[name] = {
            f: np.concatenate([p["labels"][f][np.arange(len(i)), i] for p, i in zip(items or test, idx)])
            for f in SUB
        }

    zero = [np.zeros(len(p["times"]), int) for p in test]
    record("intent, K=1", zero, lambda z: z)
    for kk in ks:
        po = predictions(test, kk)
        record(f"oracle-best, K={kk}", [p["labels"]["pdms"][:, :kk] for p in test], lambda lab: lab.argmax(1))
        record(
            f"paper: full planner, K={kk}",
            po,
            lambda o: (
                trajmem.select(
                    o["res"], scores=o["paper_s"], failure_probability=o["paper_fp"], tau=PAPER_TAU
                ).index
            ),
        )
        for o in po:
            o["cf_fp_cal"] = platt(o["cf_fp"])
            o["nd_fp_cal"] = platt_nd(o["nd_fp"])
        record(
            f"cross-fit: full planner, K={kk}",
            po,
            lambda o: cf_choice(o, (fusion.setting, tau.setting), o["cf_fp_cal"]),
        )
        if kk == K:
            record(
                f"cross-fit: full planner, NC+DAC gate, K={kk}",
                po,
                lambda o: cf_choice(o, (fusion.setting, tau_nd.setting), o["nd_fp_cal"]),
            )
            record("paper: scorer, no gate", po, lambda o: o["paper_s"].argmax(1))
            record(
                "paper: gate, no scorer",
                po,
                lambda o: trajmem.select(o["res"], failure_probability=o["paper_fp"], tau=PAPER_TAU).index,
            )
            record("cross-fit: scorer, no gate", po, lambda o: cf_choice(o, (fusion.setting, 1.0)))
            record(
                "cross-fit: gate, no scorer",
                po,
                lambda o: (
                    trajmem.select(
                        o["res"], failure_probability=o["cf_fp_cal"], tau=tau.setting, fallback="least_risk"
                    ).index
                ),
            )
            fail_t = failed(test, "dac")
            cal_t = np.concatenate([o["cf_fp_cal"].ravel() for o in po])
            ece["platt, test"] = expected_calibration_error(cal_t, fail_t)
    per_row["logged driver"] = {f: np.concatenate([p["human"][f] for p in test]) for f in SUB}
    # other queries into the same selection: what intent adds, apart from what selection adds
    cv, medoid = trajmem.ConstantVelocityProducer(enc), trajmem.MedoidProducer(mem)
    for qname, producer in (("constant velocity", cv), ("medoid query", medoid)):
        other = labelled(
            [
                item(sc, t, w, mem.search(producer.produce(w), K))
                for sc, t, w in windows(split["test"], a.stride)
            ]
        )
        oo = predictions(other, K)
        for o in oo:
            o["cf_fp_cal"] = platt(o["cf_fp"])
        record(f"{qname}, K=1", [np.zeros(len(p["times"]), int) for p in other], lambda z: z, other)
        record(
            f"{qname} + cross-fit scorer + gate, K={K}",
            oo,
            lambda o: cf_choice(o, (fusion.setting, tau.setting), o["cf_fp_cal"]),
            other,
        )
        del other, oo
    timing["test"] = time.perf_counter() - t0

    rows = []
    for name, v in per_row.items():
        iv = bootstrap_interval(100 * v["pdms"], scene_of)
        rows.append(
            {
                "row": name,
                "PDMS": iv.mean,
                "95% CI": f"{iv.lo:.1f}-{iv.hi:.1f}",
                **{f.upper(): 100 * float(np.mean(v[f])) for f in SUB if f != "pdms"},
            }
        )
    cols = ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP"]
    print(f"\ntest: {len(set(scene_of))} scenes, {len(scene_of)} scene times, K = {K}")
    print_table(rows, cols)
    pd = {n: 100 * v["pdms"] for n, v in per_row.items()}
    diffs = {}
    for recipe in ("paper", "cross-fit"):
        full = pd[f"{recipe}: full planner, K={K}"]
        diffs[f"{recipe}: full - intent@1"] = paired_difference(full, pd["intent, K=1"], scene_of)
        diffs[f"{recipe}: full - scorer, no gate"] = paired_difference(
            full, pd[f"{recipe}: scorer, no gate"], scene_of
        )
        diffs[f"{recipe}: full - gate, no scorer"] = paired_difference(
            full, pd[f"{recipe}: gate, no scorer"], scene_of
        )
        full_dac, nogate_dac = (
            100 * per_row[n]["dac"] for n in (f"{recipe}: full planner, K={K}", f"{recipe}: scorer, no gate")
        )
        diffs[f"{recipe}: DAC, full - scorer, no gate"] = paired_difference(full_dac, nogate_dac, scene_of)
        if 50 in ks and K != 50:
            diffs[f"{recipe}: K={K} - K=50"] = paired_difference(
                full, pd[f"{recipe}: full planner, K=50"], scene_of
            )
        oracle = pd[f"oracle-best, K={K}"].mean() - pd["intent, K=1"].mean()
        diffs[f"{recipe}: gap to oracle closed"] = (full.mean() - pd["intent, K=1"].mean()) / max(
            oracle, 1e-9
        )
    diffs["cross-fit: NC+DAC gate - DAC gate"] = paired_difference(
        pd[f"cross-fit: full planner, NC+DAC gate, K={K}"], pd[f"cross-fit: full planner, K={K}"], scene_of
    )
    for qname in ("constant velocity", "medoid query"):
        diffs[f"{qname} + selection - {qname}, K=1"] = paired_difference(
            pd[f"{qname} + cross-fit scorer + gate, K={K}"], pd[f"{qname}, K=1"], scene_of
        )
    drows = [
        {
            "difference (paired, PDMS points)": n,
            "mean": d if isinstance(d, float) else d.mean,
            "95% CI": "" if isinstance(d, float) else f"{d.lo:+.2f} to {d.hi:+.2f}",
        }
        for n, d in diffs.items()
    ]
    print_table(drows, ["difference (paired, PDMS points)", "mean", "95% CI"])
    plot = _plot(ks, pd, Path(a.out).with_suffix(".png") if a.out else RESULTS / "selection_pdms_vs_k.png")
    rel_path = (
        Path(a.out).with_suffix(".reliability.png") if a.out else RESULTS / "selection_gate_reliability.png"
    )
    try:
        from trajmem_models.calibration import plot_reliability

        rel_path.parent.mkdir(parents=True, exist_ok=True)
        plot_reliability(reliability, rel_path)  # validation scene times
    except ImportError:  # no matplotlib (the plots extra)
        rel_path = None
    payload = {
        "config": vars(a),
        "seeds": {f"{e}/{w}": s for (e, w), s in seeds.items()},
        "k": K,
        "test": rows,
        "differences": {n: d if isinstance(d, float) else d.as_dict() for n, d in diffs.items()},
        "validation": {
            "fusion": {"chosen": list(fusion.setting), "grid": [[list(s), v] for s, v in fusion.grid]},
            "tau": {"chosen": tau.setting, "grid": tau.grid},
            "platt": platt.as_dict(),
            "tau nc+dac": {"chosen": tau_nd.setting, "grid": tau_nd.grid},
            "platt nc+dac": platt_nd.as_dict(),
        },
        "ece": ece,
        "training": {
            "stage1": stage1_info,
            "intent": intent_info,
            "folds": fold_info,
            "scorer_paper": s_paper,
            "gate_paper": gi_paper,
            "scorer_cross_fit": s_cf,
            "gate_cross_fit": gi_cf,
            "gate_cross_fit_nc_dac": gi_nd,
        },
        "timing_s": {**timing, "total": time.perf_counter() - t_start},
        "plot": str(plot) if plot else None,
    }
    payload["reliability_plot"] = str(rel_path) if rel_path else None
    path = write_json("bench_selection", payload, a.out)
    headline = {  # the committed tables (benchmarks/results/bench_selection.headline.json)
        k: payload[k] for k in ("config", "k", "test", "differences", "ece", "timing_s")
    }
    headline["validation"] = {k: v["chosen"] for k, v in payload["validation"].items() if "chosen" in v}
    headline["test_scenes"], headline["test_scene_times"] = len(set(scene_of)), len(scene_of)
    write_json("bench_selection.headline", headline, str(path.with_name(path.stem + ".headline.json")))
    label.pool.shutdown(cancel_futures=True)
    return payload


def _plot(ks, pd, path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, style in (
        ("paper: full planner", "o-"),
        ("cross-fit: full planner", "s-"),
        ("oracle-best", "k--"),
    ):
        ax.plot(ks, [pd[f"{name}, K={k}"].mean() for k in ks], style, label=name)
    ax.axhline(pd["intent, K=1"].mean(), color="grey", ls=":", label="intent, K=1")
    ax.set_xscale("log")
    ax.set_xlabel("K (candidates scored)")
    ax.set_ylabel("PDMS (test scenes)")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
