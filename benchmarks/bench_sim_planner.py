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
nuScenes scenes of ``--data``. Closed loop: held-out scenes of each environment driven by
constant-velocity retrieval, the scene-token intent predictor at K = 1, the full planner (K =
50) and highway-env's IDM/MOBIL driver, the driving command from the ego's route
(``closed_loop.route_command``), with an image strip of one full-planner episode per
environment. Labels are computed in two processes. Every trained model is saved under
``--checkpoints`` (default ``$TRAJMEM_CACHE/sim_planner/<train>x<test>-<keys>``): ``stage1``
(reused when its recipe and training set match), ``vector-encoder``, ``intent-history``,
``intent-scene``, ``scorer``, ``gate``. Writes ``benchmarks/results/bench_sim_planner.json``, a
plot of PDMS against K and the strips.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402

SUB = ("nc", "dac", "ttc", "c", "ep", "pdms")
KS = (1, 10, 50, 100, 200, 300)
ROOT = Path(__file__).resolve().parents[2] / "shared"
CLOSED_LOOP_K = 50

# -- labelling in worker processes ------------------------------------------------------------
_SCENES: dict = {}
_PATHS: dict[str, str] = {}


def _init_worker(paths: dict[str, str]) -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    _PATHS.update(paths)


def _label_job(job: tuple[str, np.ndarray, np.ndarray]) -> dict:
    from trajmem_models.labels import PDMEvaluator, load_scene

    name, times, cands = job
    if name not in _SCENES:
        _SCENES.clear()  # one scene at a time per worker: memory stays flat
        _SCENES[name] = load_scene(_PATHS[name])
    sc = _SCENES[name]
    ev = PDMEvaluator([sc])
    labs = [ev.label_one(sc, int(t), cands[i]) for i, t in enumerate(times)]
    return {
        "labels": {f: np.stack([x[f] for x in labs]) for f in SUB},
        "human": {f: np.array([x["_human"][f] for x in labs]) for f in SUB},
    }


class Labeller:
    """The built-in evaluator over a pool of processes; counts candidates and seconds."""

    def __init__(self, paths: dict[str, str], workers: int) -> None:
        self.pool = ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(paths,))
        self.n, self.seconds = 0, 0.0

    def __call__(self, jobs: list[tuple[str, np.ndarray, np.ndarray]]) -> list[dict]:
        t0 = time.perf_counter()
        out = list(self.pool.map(_label_job, jobs, chunksize=4))
        self.seconds += time.perf_counter() - t0
        self.n += sum(int(np.prod(c.shape[:2])) for _, _, c in jobs)
        return out


def _gen(job: tuple[str, list[int], float]) -> list[str]:
    from trajmem_models.sim import generate_scenes

    env, seeds, duration = job
    return [str(generate_scenes(env, 1, seed=s, duration_s=duration, progress=False)[0]) for s in seeds]


def memory_encoder(a, tr_w, directory: Path):
    """The memory's trajectory encoder: Fourier keys, or a small Stage-1 encoder trained on the
    training scenes' futures (a twentieth of the scenes validates; dropout 0, lr 2e-3, batch
    256, float32: the recipe of benchmarks/README's best small encoder), reused from
    ``directory`` when it was trained with the same recipe on the same scenes."""
    import hashlib

    from trajmem.encoders import TrainConfig, TrajectoryEncoder, TrajectoryEncoderConfig, train_autoencoder

    if a.keys == "fourier":
        return trajmem.encoders.FourierEncoder(), {"keys": "fourier"}
    names = [sc.name for sc, _, _ in tr_w]
    held = {n for i, n in enumerate(sorted(names)) if i % 20 == 0}
    tr = np.concatenate([w.future for sc, _, w in tr_w if sc.name not in held])
    va = np.concatenate([w.future for sc, _, w in tr_w if sc.name in held])
    cfg = TrajectoryEncoderConfig.small(dropout=0.0)
    tc = TrainConfig(epochs=a.stage1_epochs, lr=2e-3, batch_size=256, amp="off")
    recipe = {
        "config": cfg.to_json(),
        "train": {k: getattr(tc, k) for k in ("epochs", "lr", "batch_size", "seed")},
        "scenes": hashlib.sha256("\n".join(names).encode()).hexdigest()[:16],
        "n_train": len(tr),
    }
    meta = directory / "config.json"
    if meta.exists() and json.loads(meta.read_text()).get("training", {}).get("recipe") == recipe:
        print(f"stage 1: reusing {directory}", flush=True)
        return TrajectoryEncoder.load(directory), json.loads(meta.read_text())["training"]
    r = train_autoencoder(tr, va, config=cfg, train_config=tc, progress=True)
    info = {**r.summary(), "recipe": recipe}
    r.encoder.save(directory, extra={"training": info})
    print(
        f"stage 1: val ADE {r.untrained_val_ade:.2f} -> {r.best_val_ade:.3f} m in {r.seconds:.0f} s",
        flush=True,
    )
    return r.encoder, info


def route_completion(episodes) -> float | None:
    """Mean route completion of the episodes that have a route (None where none has)."""
    got = [e.route_completion for e in episodes if e.route_completion is not None]
    return float(np.mean(got)) if got else None


def tau_from_validation(
    items, scorer, gate, context_cls, grid=(0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
):
    """The gate threshold of best mean selected PDMS (scorer + gate) on labelled validation
    items — the paper's 0.2 assumes its gate's calibration; this gate is trained with a positive
    weight of 8, which moves its probabilities up. Returns ``(tau, {tau: PDMS})``."""
    import torch

    scored = []
    for p in items:
        w = p["win"]
        ctx = context_cls(speed=torch.as_tensor(w.speed), command=torch.as_tensor(w.command),
                          scene=torch.as_tensor(p["tok"]))  # fmt: skip
        scored.append((scorer.score(p["res"], ctx), gate.failure_probability(p["res"], ctx), p))
    curve = {}
    for tau in grid:
        got = []
        for s, fp, p in scored:
            idx = trajmem.select(p["res"], scores=s, failure_probability=fp, tau=tau).index
            got.append(p["labels"]["pdms"][np.arange(len(idx)), idx])
        curve[tau] = round(float(np.concatenate(got).mean()) * 100, 2)
    best = max(curve, key=lambda t: (curve[t], -abs(t - 0.2)))  # ties: nearest the paper's 0.2
    return best, curve


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem_models.intent import IntentBatch, IntentConfig, IntentPredictor
    from trajmem_models.labels import load_scene, load_scenes
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionContext,
        SelectionData,
        SelectionTrainConfig,
        load_gate,
        load_scorer,
        train_gate,
        train_scorer,
    )
    from trajmem_models.sim import ENVS, split_seeds
    from trajmem_models.sim.closed_loop import RetrievalDriver, SceneRetrievalDriver, drive
    from trajmem_models.training import IntentSamples, IntentTrainConfig, VectorScenes, train_intent
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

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
    ap.add_argument("--navsim", type=int, default=40, help="held-out scene times NAVSIM's scorer labels too")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="labelling processes")
    ap.add_argument("--data", default=str(ROOT / "data"), help="real data: windows, vocabulary, nuScenes")
    ap.add_argument("--vendor", default=str(ROOT / "vendor"), help="NAVSIM's sources")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.manual_seed(42)
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    envs = sorted(ENVS)
    # -- scenes, split by seed (made in parallel, cached) ---------------------------------------
    seeds = split_seeds(a.train, a.test, envs, test_start=a.test_seeds)
    jobs = [(env, seeds[(env, w)][i :: a.workers], a.duration) for env in envs for w in ("train", "test")
            for i in range(a.workers)]  # fmt: skip
    with ProcessPoolExecutor(a.workers) as pool:
        made = list(pool.map(_gen, jobs))
    paths = [p for part in made for p in part]
    scenes = {}
    for p in paths:
        sc = load_scene(p)
        scenes[sc.name] = sc
    split = {
        w: [scenes[f"{env}-{s:06d}"] for env in envs for s in seeds[(env, w)]] for w in ("train", "test")
    }
    train, test = split["train"], split["test"]
    env_of = {sc.name: sc.meta["env"] for sc in train + test}
    timing["scenes"] = time.perf_counter() - t_start
    print(f"{len(train)} training and {len(test)} held-out scenes ({timing['scenes']:.0f} s)", flush=True)
    label = Labeller({sc.name: p for sc, p in zip(scenes.values(), paths)}, a.workers)

    def windows(scene_list, stride):
        out = []
        for sc in scene_list:
            times = sc.eligible_times()[::stride]
            if len(times):
                out.append((sc, times, SceneWindows(sc, times)))
        return out

    from trajmem.cache import cache_dir

    ckpt = Path(a.checkpoints) if a.checkpoints else cache_dir("sim_planner", f"{a.train}x{a.test}-{a.keys}")
    tr_w = windows(train, 1)
    fut = np.concatenate([w.future for _, _, w in tr_w])
    t0 = time.perf_counter()
    enc, stage1_info = memory_encoder(a, tr_w, ckpt / "stage1")
    timing["stage1"] = time.perf_counter() - t0
    speed0 = np.linalg.norm(fut[:, 0, :2], axis=1) / 0.5  # each row's initial speed (m/s)
    logs = np.concatenate([[sc.name] * len(t) for sc, t, _ in tr_w])
    mem = trajmem.TrajectoryMemory.build(fut, enc, metadata={"log": logs, "speed0": speed0}, progress=False)
    K = min(a.k, len(mem))
    others = {}
    data = Path(a.data)
    if (data / "real_windows.npz").exists():
        rw = trajmem.data.load_windows(data / "real_windows.npz")
        others["real windows"] = trajmem.TrajectoryMemory.build(rw.future, enc, progress=False)
    if (data / "vocab_nuplan_8192.npy").exists():
        vocab = trajmem.data.from_navsim_poses(np.load(data / "vocab_nuplan_8192.npy"))
        others["nuPlan vocabulary"] = trajmem.TrajectoryMemory.build(vocab, enc, progress=False)
    print(
        f"memory: {len(mem):,} training windows; others: {[(k, len(m)) for k, m in others.items()]}",
        flush=True,
    )
    names = ("intent-history", "intent-scene", "vector-encoder", "scorer", "gate")
    reuse = a.reuse and all((ckpt / x / "config.json").exists() for x in names)
    if a.reuse and not reuse:
        print(f"--reuse: no complete set of models in {ckpt}; training them", flush=True)
    run_file = ckpt / "run.json"
    run_info = json.loads(run_file.read_text()) if reuse and run_file.exists() else {}
    if reuse:
        print(f"reusing the models of {ckpt}", flush=True)
        vec = VectorSceneEncoder.load(ckpt / "vector-encoder")
        vec.eval()
        pred_h = IntentPredictor.load(ckpt / "intent-history", trajectory_fingerprint=enc.fingerprint)
        pred = IntentPredictor.load(ckpt / "intent-scene", trajectory_fingerprint=enc.fingerprint)
    else:
        # -- vector scene inputs of every training window -------------------------------------------
        vcfg = VectorSceneConfig(width=64, max_agents=16, max_lanes=24)
        vec = VectorSceneEncoder(vcfg)
        t0 = time.perf_counter()
        feats = [vec.featurize(sc, times) for sc, times, _ in tr_w]
        agents = np.concatenate([f[0].numpy() for f in feats])
        lanes = np.concatenate([f[1].numpy() for f in feats])
        timing["featurize"] = time.perf_counter() - t0
        # -- intent predictors: history + command, and + scene tokens trained end to end -------------
        hist = np.concatenate([w.history for _, _, w in tr_w])
        cmd = np.concatenate([w.command for _, _, w in tr_w])
        samples = IntentSamples(ids=[str(i) for i in range(len(hist))], history=hist, command=cmd, future=fut)
        n = len(hist)
        val_n = max(64, n // 20)
        order = np.random.default_rng(42).permutation(n)
        itc = IntentTrainConfig(lr=1e-3, epochs=a.epochs, batch_size=64, keep="best", amp="off")
        base = dict(trajectory_encoder=enc, train_config=itc, progress=True)
        t0 = time.perf_counter()
        cfg_h = IntentConfig.small(latent_dim=enc.latent_dim, use_images=False, width=64, depth=2, heads=4)
        ir_h = train_intent(samples, order[val_n:], order[:val_n], config=cfg_h, **base)
        timing["intent_history"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cfg_s = IntentConfig.small(
            latent_dim=enc.latent_dim, scene_dim=vec.token_dim, width=64, depth=2, heads=4
        )
        ir = train_intent(samples, order[val_n:], order[:val_n], config=cfg_s,
                          vector_scenes=VectorScenes(vec, agents, lanes), **base)  # fmt: skip
        timing["intent_scene"] = time.perf_counter() - t0
        vec.eval()
        print(
            f"intent (history): val cos {ir_h.initial_val_cos:.3f} -> {ir_h.best_val_cos:.3f}; "
            f"(+ scene, end to end): {ir.initial_val_cos:.3f} -> {ir.best_val_cos:.3f}",
            flush=True,
        )
        pred, pred_h = ir.predictor, ir_h.predictor
        del agents, lanes

    def tokens(sc, times):
        with torch.no_grad():
            return vec.tokens(vec.featurize(sc, times)).numpy()

    def intent_query(w, tok):
        return pred.produce(IntentBatch(history=w.history, command=w.command, scene=tok))

    # -- scorer and gate on labels of the predictor's own candidates --------------------------
    def retrieve(items, k, memory=mem, exclude_own=True):
        out = []
        for sc, times, w in items:
            tok = tokens(sc, times)
            excl = {"log": np.array([sc.name] * len(times))} if exclude_own and memory is mem else None
            out.append({"scene": sc, "times": times, "win": w, "tok": tok,
                        "res": memory.search(intent_query(w, tok), k, exclude=excl)})  # fmt: skip
        return out

    def with_labels(items, field="res"):
        got = label([(p["scene"].name, p["times"], p[field].trajectories) for p in items])
        for p, g in zip(items, got):
            p["labels" if field == "res" else f"labels_{field}"] = g["labels"]
            p["human"] = g["human"]
        return items

    k_train = min(64, K)
    if reuse:
        scorer = load_scorer(ckpt / "scorer")
        gate = load_gate(ckpt / "gate", scorer)
        s_info = json.loads((ckpt / "scorer" / "config.json").read_text()).get("training", {})
        g_info = json.loads((ckpt / "gate" / "config.json").read_text()).get("training", {})
        if "tau" in run_info:
            tau_val, tau_curve = run_info["tau"], {float(k): v for k, v in run_info["tau_curve"].items()}
        else:  # the same validation items as training chose them, labelled again
            items = retrieve(windows(train, a.label_stride), k_train)
            perm = np.random.default_rng(42).permutation(len(items))
            val = with_labels([items[i] for i in perm[: max(1, len(items) // 10)]])
            tau_val, tau_curve = tau_from_validation(val, scorer, gate, SelectionContext)
            del items, val
        print(f"gate threshold from validation: tau = {tau_val} ({tau_curve})", flush=True)
    else:
        t0 = time.perf_counter()
        lab_tr = with_labels(retrieve(windows(train, a.label_stride), k_train))
        timing["training_labels"] = time.perf_counter() - t0
        print(f"training labels: {label.n:,} candidates ({label.n / label.seconds:.0f}/s)", flush=True)

        def sel_data(items):
            return SelectionData(
                traj=torch.as_tensor(
                    np.concatenate([p["res"].trajectories for p in items]), dtype=torch.float32
                ),
                labels={
                    f: torch.as_tensor(np.concatenate([p["labels"][f] for p in items]), dtype=torch.float32)
                    for f in SUB
                },  # fmt: skip
                speed=torch.as_tensor(np.concatenate([p["win"].speed for p in items])),
                command=torch.as_tensor(np.concatenate([p["win"].command for p in items])),
                scene=torch.as_tensor(np.concatenate([p["tok"] for p in items])),
            )

        # validation: a tenth of the labelled training scenes, drawn across every environment (the
        # items are ordered by environment: a plain head would validate on highway scenes only)
        lab_tr = [lab_tr[i] for i in np.random.default_rng(42).permutation(len(lab_tr))]
        cut = max(1, len(lab_tr) // 10)
        scfg = ScorerConfig(scene_dim=vec.token_dim, width=64, depth=2, heads=4)
        t0 = time.perf_counter()
        stc = SelectionTrainConfig(epochs=(5, 3), batch_size=32, lr=(3e-4, 6e-5), ego_lr=(1e-3, 2e-4))
        scorer, s_info = train_scorer(sel_data(lab_tr[cut:]), sel_data(lab_tr[:cut]), cfg=scfg, tc=stc,
                                      progress=False)  # fmt: skip
        gate, g_info = train_gate(scorer, sel_data(lab_tr[cut:]), sel_data(lab_tr[:cut]), progress=False)
        timing["selection"] = time.perf_counter() - t0
        tau_val, tau_curve = tau_from_validation(lab_tr[:cut], scorer, gate, SelectionContext)
        print(f"gate threshold from validation: tau = {tau_val} ({tau_curve})", flush=True)
        from dataclasses import asdict

        from trajmem_models.scorer import save_module

        pred_h.save(ckpt / "intent-history")
        pred.save(ckpt / "intent-scene")
        vec.save(ckpt / "vector-encoder")
        save_module(scorer, ckpt / "scorer", {"config": asdict(scfg), "training": s_info})
        save_module(gate, ckpt / "gate", {"hidden": 256, "training": g_info})
        print(f"checkpoints: {ckpt}", flush=True)
        del lab_tr
        run = {"intent": ir.summary(), "intent_history_only": ir_h.summary(), "tau": tau_val,
               "tau_curve": {str(k): v for k, v in tau_curve.items()}, "timing_s": dict(timing)}  # fmt: skip
        run_file.write_text(json.dumps(run, default=str, indent=1))
    # -- held-out evaluation -------------------------------------------------------------------
    cv = trajmem.ConstantVelocityProducer(enc)
    medoid = trajmem.MedoidProducer(mem)
    rows: dict[str, dict[str, list]] = {}

    def add(name, p, lab, chosen_traj, store=rows):
        r = store.setdefault(name, {"scene": [], "env": [], "ade1": [], **{f: [] for f in SUB}})
        m = len(lab["pdms"])
        r["scene"] += [p["scene"].name] * m
        r["env"] += [env_of.get(p["scene"].name, "nuscenes")] * m
        for f in SUB:
            r[f] += list(np.asarray(lab[f], float))
        r["ade1"] += list(np.linalg.norm(chosen_traj[..., :2] - p["win"].future[..., :2], axis=-1).mean(-1))

    def pick(lab, res, idx):
        b = np.arange(len(idx))
        return {f: lab[f][b, idx] for f in SUB}, res.trajectories[b, idx]

    def head(res, kk):
        return trajmem.SearchResult(ids=res.ids[:, :kk], scores=res.scores[:, :kk],
                                    trajectories=res.trajectories[:, :kk], rows=res.rows[:, :kk],
                                    fingerprint=res.fingerprint)  # fmt: skip

    gate_stats: dict[str, list] = {}  # fallbacks, share of candidates kept, scene times

    def choose(res, ctx):
        """The full planner's choice among ``res``: scorer and gate (tau = 0.2)."""
        s, fp = scorer.score(res, ctx), gate.failure_probability(res, ctx)
        return trajmem.select(res, scores=s, failure_probability=fp, tau=0.2).index

    def planner_rows(items, store, *, ks=KS, windowed=True, memories=others, prefix=""):
        """Every row of the table for ``items`` (labelled retrievals of the scene-token predictor)."""
        for p in items:
            w, res = p["win"], p["res"]
            ctx = SelectionContext(speed=torch.as_tensor(w.speed), command=torch.as_tensor(w.command),
                                   scene=torch.as_tensor(p["tok"]))  # fmt: skip
            s, fp = scorer.score(res, ctx), gate.failure_probability(res, ctx)
            p["extra"] = {
                "medoid": mem.search(medoid.produce(w), 1),
                "cv": mem.search(cv.produce(w), 1),
                "intent_h": mem.search(pred_h.produce(IntentBatch(history=w.history, command=w.command)), 1),
            }
            if windowed:
                v = w.speed.astype(float)
                gap = np.sort(np.abs(speed0[None, :] - v[:, None]), axis=1)[:, K - 1]
                rad = np.maximum(2.0, gap)  # ±2 m/s, widened to the K rows nearest in speed
                p["extra"]["window"] = mem.search(
                    intent_query(w, p["tok"]), K, where={"speed0": (v - rad, v + rad)}
                )
            for name, m in memories.items():
                p["extra"][name] = m.search(intent_query(w, p["tok"]), min(50, len(m)))
            p["fp"], p["s"], p["ctx"] = fp, s, ctx
        keys = list(items[0]["extra"]) if items else []
        got = {
            k: label([(p["scene"].name, p["times"], p["extra"][k].trajectories) for p in items]) for k in keys
        }
        for i, p in enumerate(items):
            res, lab, s, fp, w = p["res"], p["labels"], p["s"], p["fp"], p["win"]
            zero = np.zeros(len(p["times"]), int)
            ctx = p.pop("ctx")
            for key, name in (("medoid", "medoid query, K=1"), ("cv", "constant velocity, K=1"),
                              ("intent_h", "intent (history + command), K=1")):  # fmt: skip
                add(prefix + name, p, *pick(got[key][i]["labels"], p["extra"][key], zero), store=store)
            add(prefix + "intent (+ scene tokens), K=1", p, *pick(lab, res, zero), store=store)
            add(prefix + "scorer, no gate", p, *pick(lab, res, s.argmax(1)), store=store)
            gi = trajmem.select(res, failure_probability=fp, tau=0.2).index
            add(prefix + "gate, no scorer", p, *pick(lab, res, gi), store=store)
            for kk in ks:
                if kk <= res.k:
                    sel = trajmem.select(
                        head(res, kk), scores=s[:, :kk], failure_probability=fp[:, :kk], tau=0.2
                    )
                    add(prefix + f"full planner, K={kk}", p, *pick(lab, res, sel.index), store=store)
                    g = gate_stats.setdefault(prefix + f"K={kk}, tau=0.2", [0, 0.0, 0])
                    g[0] += int(sel.fell_back.sum())
                    g[1] += float((fp[:, :kk] <= 0.2).mean(1).sum())
                    g[2] += len(sel.index)
            if tau_val != 0.2:
                gi = trajmem.select(res, failure_probability=fp, tau=tau_val).index
                add(
                    prefix + f"gate, no scorer, tau={tau_val} (validation)",
                    p,
                    *pick(lab, res, gi),
                    store=store,
                )
                for kk in (50, res.k):
                    sel = trajmem.select(head(res, kk), scores=s[:, :kk], failure_probability=fp[:, :kk],
                                         tau=tau_val)  # fmt: skip
                    name = f"full planner, K={kk}, tau={tau_val} (validation)"
                    add(prefix + name, p, *pick(lab, res, sel.index), store=store)
            if "window" in got:
                wr = p["extra"]["window"]
                idx = choose(wr, ctx)
                add(
                    prefix + "full planner, speed window ±2 m/s",
                    p,
                    *pick(got["window"][i]["labels"], wr, idx),
                    store=store,
                )
            for name in memories:
                mr, ml = p["extra"][name], got[name][i]["labels"]
                add(prefix + f"intent, K=1, memory: {name}", p, *pick(ml, mr, zero), store=store)
                idx = choose(mr, ctx)
                add(prefix + f"full planner, K={mr.k}, memory: {name}", p, *pick(ml, mr, idx), store=store)
                add(prefix + f"oracle-best of {mr.k}, memory: {name}", p, *pick(ml, mr, ml["pdms"].argmax(1)),
                    store=store)  # fmt: skip
            add(prefix + "oracle-best candidate", p, *pick(lab, res, lab["pdms"].argmax(1)), store=store)
            add(prefix + "logged driver", p, p["human"], w.future, store=store)
            p.pop("extra")

    t0 = time.perf_counter()
    lab_te = with_labels(retrieve(windows(test, a.stride), K, exclude_own=False))
    planner_rows(lab_te, rows)
    timing["evaluation"] = time.perf_counter() - t0
    for key, (fell, kept, n) in gate_stats.items():
        print(f"gate at {key}: every candidate rejected at {fell / max(n, 1):.1%} of scene times, "
              f"{kept / max(n, 1):.1%} of candidates kept")  # fmt: skip
    gate_stats_sim = dict(gate_stats)
    gate_stats.clear()  # what follows (nuScenes) counts on its own
    # -- tables ----------------------------------------------------------------------------------
    rng = np.random.default_rng(42)

    def table(store, mask_env=None):
        out = []
        for name, r in store.items():
            scn = np.array(r["scene"])
            keep = np.ones(len(scn), bool) if mask_env is None else np.array(r["env"]) == mask_env
            names = np.unique(scn[keep])
            if not len(names):
                continue
            per_scene = {
                f: np.array([np.mean(np.array(r[f])[keep & (scn == s)]) for s in names])
                for f in (*SUB, "ade1")
            }
            pd = per_scene["pdms"]
            boots = [pd[rng.integers(0, len(pd), len(pd))].mean() for _ in range(1000)]
            lo, hi = np.percentile(boots, [2.5, 97.5])
            out.append({"row": name, "PDMS": 100 * pd.mean(), "95% CI": f"{100 * lo:.1f}-{100 * hi:.1f}",
                        **{f.upper(): 100 * float(per_scene[f].mean()) for f in SUB if f != "pdms"},
                        "minADE@1": float(per_scene["ade1"].mean()), "scenes": len(names)})  # fmt: skip
        return out

    cols = ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP", "minADE@1", "scenes"]
    tables = {}
    print(f"\nheld-out scenes, every {a.stride}-th time, K = {K}")
    for env in [None, *envs]:
        print(f"\n{env or 'pooled'}")
        tables[env or "pooled"] = table(rows, env)
        print_table(tables[env or "pooled"], cols)
    # -- NAVSIM's own scorer on simulated scenes ---------------------------------------------------
    navsim = None
    vendor = Path(a.vendor)
    if a.navsim and (vendor / "navsim").is_dir():
        for sub in ("navsim", "nuplan-devkit"):
            if str(vendor / sub) not in sys.path:
                sys.path.append(str(vendor / sub))
        import warnings

        from trajmem_models.labels.navsim_scorer import NavsimScorer

        t0 = time.perf_counter()
        picks = lab_te[:: max(1, len(lab_te) // a.navsim)][: a.navsim]
        eq = {f: [] for f in ("nc", "dac", "ttc", "c")}
        dp, n_nav = [], 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for p in picks:
                sc, t = p["scene"], int(p["times"][0])
                cands = p["res"].trajectories[0, :32]
                got = NavsimScorer([sc]).label_one(sc, t, cands)
                ours = {f: p["labels"][f][0, :32] for f in SUB}
                for f in eq:
                    eq[f] += list(np.asarray(got[f]) == ours[f])
                dp += list(np.abs(np.asarray(got["pdms"]) - ours["pdms"]))
                n_nav += len(cands)
        navsim = {"candidates": n_nav, "scene_times": len(picks),
                  **{f"{f}_equal": float(np.mean(v)) for f, v in eq.items()},
                  "mean_abs_dpdms": float(np.mean(dp)), "max_abs_dpdms": float(np.max(dp)),
                  "seconds": time.perf_counter() - t0}  # fmt: skip
        print(f"\nNAVSIM's scorer vs the built-in one on {n_nav} simulated candidates: {navsim}", flush=True)
    # -- transfer to the seven real nuScenes scenes ---------------------------------------------------
    transfer = None
    if (data / "scenes_nuscenes_mini").is_dir():
        t0 = time.perf_counter()
        real = load_scenes(data / "scenes_nuscenes_mini")
        label.pool.shutdown()
        done = (label.n, label.seconds)
        label = Labeller(
            {sc.name: str(data / "scenes_nuscenes_mini" / f"{sc.name}.npz") for sc in real}, a.workers
        )
        label.n, label.seconds = done
        real_items = with_labels(retrieve(windows(real, 10), K, exclude_own=False))
        t_rows: dict[str, dict[str, list]] = {}
        planner_rows(real_items, t_rows, ks=(1, 50, 300), windowed=False,
                     memories={k: m for k, m in others.items() if k == "real windows"})  # fmt: skip
        transfer = table(t_rows)
        timing["transfer"] = time.perf_counter() - t0
        print("\nthe same models on the seven nuScenes scenes (every 10th eligible time)")
        print_table(transfer, cols)
    label.pool.shutdown()
    # -- PDMS against K ----------------------------------------------------------------------
    plot = None
    try:
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.5))
        for env in ["pooled", *envs]:
            pts = [(kk, r["PDMS"]) for kk in KS for r in tables[env] if r["row"] == f"full planner, K={kk}"]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=env)
        ax.set_xscale("log")
        ax.set_xlabel("K (candidates)")
        ax.set_ylabel("PDMS of the full planner")
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        plot = RESULTS / "sim_planner_pdms_vs_k.png"
        plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(plot, dpi=120)
        plt.close(fig)
    except ImportError:
        plt = None
    # -- closed loop -----------------------------------------------------------------------------
    cl_rows, strips = [], {}
    if a.closed_loop:
        t0 = time.perf_counter()
        full = RetrievalPlanner(
            pred, mem, k=CLOSED_LOOP_K, scorer=scorer, gate=gate, tau=0.2, exclude_column=None
        )
        drivers = {
            "constant-velocity retrieval": RetrievalDriver(
                RetrievalPlanner(cv, mem, k=1, exclude_column=None)
            ),
            "intent (+ scene tokens), K=1": SceneRetrievalDriver(
                RetrievalPlanner(pred, mem, k=1, exclude_column=None), vec
            ),  # fmt: skip
            f"full planner, K={CLOSED_LOOP_K}": SceneRetrievalDriver(full, vec),
            "IDM/MOBIL (highway-env)": "idm",
        }
        for env in envs:
            env_seeds = [sc.meta["seed"] for sc in test if sc.meta["env"] == env][: a.closed_loop]
            for name, drv in drivers.items():
                eps = [drive(env, s, drv, duration_s=a.duration, name=name) for s in env_seeds]
                dist = sum(e.distance_m for e in eps)
                turns = np.sum([e.commands for e in eps], axis=0)
                cl_rows.append({"env": env, "driver": name, "episodes": len(eps),
                                "collisions_per_km": sum(e.collisions for e in eps) / max(dist / 1000, 1e-9),
                                "collided": float(np.mean([e.collisions for e in eps])),
                                "offroad_s": float(np.mean([e.offroad_s for e in eps])),
                                "progress_m": float(np.mean([e.distance_m for e in eps])),
                                "uncomfortable_plans": float(np.mean([e.uncomfortable_plans for e in eps])),
                                "completion": float(np.mean([e.completed for e in eps])),
                                "commands_lsr": "/".join(str(int(c)) for c in turns),
                                "route_completion": route_completion(eps)})  # fmt: skip
            if plt is not None and env_seeds:  # one full-planner episode per environment, as images
                shown = drivers[f"full planner, K={CLOSED_LOOP_K}"]
                ep = drive(env, env_seeds[0], shown, duration_s=a.duration, render=True)
                frames = ep.frames[:: max(1, len(ep.frames) // 6)][:6]
                fig, axes = plt.subplots(1, len(frames), figsize=(2.6 * len(frames), 2.2))
                for i, (axi, fr) in enumerate(zip(np.atleast_1d(axes), frames)):
                    axi.imshow(fr)
                    axi.set_axis_off()
                    axi.set_title(f"t = {i * max(1, len(ep.frames) // 6) * 0.5:.1f} s", fontsize=8)
                what = (
                    f"{env}, seed {env_seeds[0]}: the full planner driving (collided: {bool(ep.collisions)})"
                )
                fig.suptitle(what, fontsize=9)
                fig.tight_layout()
                strips[env] = str(RESULTS / f"sim_closed_loop_{env}.png")
                fig.savefig(strips[env], dpi=100)
                plt.close(fig)
        timing["closed_loop"] = time.perf_counter() - t0
        print("\nclosed loop")
        print_table(cl_rows, ["env", "driver", "episodes", "collisions_per_km", "collided", "offroad_s",
                              "progress_m", "uncomfortable_plans", "completion", "route_completion",
                              "commands_lsr"])  # fmt: skip
    payload = {
        "tables": tables,
        "transfer_nuscenes": transfer,
        "navsim_agreement": navsim,
        "closed_loop": cl_rows,
        "closed_loop_strips": strips,
        "train_scenes": len(train),
        "test_scenes": len(test),
        "memory": len(mem),
        "keys": a.keys,
        "stage1": stage1_info,
        "checkpoints": str(ckpt),
        "intent": run_info.get("intent", f"reused from {ckpt}") if reuse else ir.summary(),
        "intent_history_only": run_info.get("intent_history_only", f"reused from {ckpt}")
        if reuse
        else ir_h.summary(),
        "reused_models": reuse,
        "scorer": s_info,
        "gate": g_info,
        "gate_tau_validation": {"tau": tau_val, "curve": {str(k): v for k, v in tau_curve.items()}},
        "gate_stats": {
            k: {"fell_back": g[0] / max(g[2], 1), "kept": g[1] / max(g[2], 1)}
            for k, g in gate_stats_sim.items()
        },  # fmt: skip
        "label_throughput": label.n / max(label.seconds, 1e-9),
        "timing_s": timing,
        "plot": None if plot is None else str(plot),
        "seconds": time.perf_counter() - t_start,
        "args": vars(a),
    }
    write_json("bench_sim_planner", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
