"""The retrieval planner and the paper's ablations on simulated scenes with scale (highway-env),
open loop (NAVSIM's protocol) and closed loop.

    python benchmarks/bench_sim_planner.py                       # 2,000 train / 300 test scenes
    python benchmarks/bench_sim_planner.py --train 200 --test 40 --closed-loop 4   # a quick look

Scenes: ``trajmem_models.sim`` (highway, merge, roundabout, intersection; seeds split by
``split_of``), cached in ``$TRAJMEM_CACHE/sim``. Memory: the ego futures of the training scenes
(every eligible time, 2 s history, 4 s future), Fourier keys, with each row's initial speed as
metadata (``speed0``). Intent predictor: history + command (no scene tokens), trained on the
training scenes' windows. Scorer and gate: the vector scene encoder's tokens (frozen at its
seeded initialisation), trained on the built-in evaluator's labels of the candidates the
trained predictor itself retrieves on the training scenes (as the paper does), every
``--label-stride``-th time. Evaluation: every ``--stride``-th eligible time of the held-out
scenes; 95 % bootstrap intervals over scenes (1,000 resamples, seed 42). Rows: medoid query,
constant velocity K = 1, intent K = 1, scorer without gate, gate without scorer, the full
planner (and with a speed window ``where={"speed0": (v − 2, v + 2)}``), the K sweep, the
oracle-best candidate, the logged driver; minADE@1 of the chosen trajectory. Closed loop: held-
out scenes of each environment driven by constant-velocity retrieval, the intent predictor at
K = 1 and highway-env's IDM/MOBIL driver. Writes ``benchmarks/results/bench_sim_planner.json``
and a plot of PDMS against K.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, print_table, write_json  # noqa: E402

import trajmem  # noqa: E402

SUB = ("nc", "dac", "ttc", "c", "ep", "pdms")
KS = (1, 10, 50, 100, 200, 300)


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.labels import PDMEvaluator, load_scene
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionContext,
        SelectionData,
        SelectionTrainConfig,
        train_gate,
        train_scorer,
    )
    from trajmem_models.sim import ENVS, generate_scenes, split_of
    from trajmem_models.sim.closed_loop import RetrievalDriver, drive
    from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=2000, help="training scenes in all (split over the envs)")
    ap.add_argument("--test", type=int, default=300, help="held-out scenes in all")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--stride", type=int, default=10, help="evaluate every STRIDE-th eligible time")
    ap.add_argument("--label-stride", type=int, default=20, help="label every N-th training time")
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--closed-loop", type=int, default=10, help="episodes per environment and driver")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.manual_seed(42)
    t_start = time.perf_counter()
    envs = sorted(ENVS)
    # -- scenes, split by seed --------------------------------------------------------------
    per_env_train, per_env_test = -(-a.train // len(envs)), -(-a.test // len(envs))
    split: dict[str, list] = {"train": [], "test": []}
    for env in envs:
        need = {"train": per_env_train, "test": per_env_test}
        seed = 1
        while need["train"] or need["test"]:
            which = split_of(seed)
            if need[which]:
                path = generate_scenes(env, 1, seed=seed, duration_s=a.duration, progress=False)[0]
                split[which].append(load_scene(path))
                need[which] -= 1
            seed += 1
        print(f"{env}: scenes ready", flush=True)
    train, test = split["train"], split["test"]
    env_of = {sc.name: sc.meta["env"] for sc in train + test}
    print(
        f"{len(train)} training and {len(test)} held-out scenes ({time.perf_counter() - t_start:.0f} s)",
        flush=True,
    )

    def windows(scenes, stride):
        out = []
        for sc in scenes:
            times = sc.eligible_times()[::stride]
            if len(times):
                out.append((sc, times, SceneWindows(sc, times)))
        return out

    enc = trajmem.encoders.FourierEncoder()
    tr_w = windows(train, 1)
    fut = np.concatenate([w.future for _, _, w in tr_w])
    speed0 = np.linalg.norm(fut[:, 0, :2], axis=1) / 0.5  # each row's initial speed (m/s)
    logs = np.concatenate([[sc.name] * len(t) for sc, t, _ in tr_w])
    mem = trajmem.TrajectoryMemory.build(fut, enc, metadata={"log": logs, "speed0": speed0}, progress=False)
    print(f"memory: {len(mem):,} training windows", flush=True)
    K = min(a.k, len(mem))
    # -- intent predictor (history + command) ------------------------------------------------
    hist = np.concatenate([w.history for _, _, w in tr_w])
    cmd = np.concatenate([w.command for _, _, w in tr_w])
    samples = IntentSamples(ids=[str(i) for i in range(len(hist))], history=hist, command=cmd, future=fut)
    n = len(hist)
    val_n = max(64, n // 20)
    rng = np.random.default_rng(42)
    order = rng.permutation(n)
    cfg = IntentConfig.small(latent_dim=enc.latent_dim, use_images=False, width=64, depth=2, heads=4)
    t0 = time.perf_counter()
    itc = IntentTrainConfig(lr=1e-3, epochs=a.epochs, batch_size=64, keep="best", amp="off")
    ir = train_intent(
        samples,
        order[val_n:],
        order[:val_n],
        trajectory_encoder=enc,
        config=cfg,
        train_config=itc,
        progress=True,
    )
    intent_s = time.perf_counter() - t0
    print(
        f"intent: val cos {ir.initial_val_cos:.3f} -> {ir.best_val_cos:.3f} in {intent_s:.0f} s", flush=True
    )
    pred = ir.predictor

    def intent_query(w):
        return pred.produce(IntentBatch(history=w.history, command=w.command))

    # -- scorer and gate on labels of the predictor's own candidates ------------------------
    ev = PDMEvaluator(train + test)
    vec = VectorSceneEncoder(VectorSceneConfig(width=64, max_agents=16, max_lanes=24))

    def labelled(items, query, k, exclude_own=True):
        out, n_lab, secs = [], 0, 0.0
        for sc, times, w in items:
            with torch.no_grad():
                tok = vec.tokens(vec.featurize(sc, times)).numpy()
            q = query(w)
            res = mem.search(q, k, exclude={"log": np.array([sc.name] * len(times))} if exclude_own else None)
            t1 = time.perf_counter()
            labs = [ev.label_one(sc, int(t), res.trajectories[i]) for i, t in enumerate(times)]
            secs += time.perf_counter() - t1
            n_lab += len(times) * k
            out.append({"scene": sc, "times": times, "win": w, "tok": tok, "res": res,
                        "labels": {f: np.stack([x[f] for x in labs]) for f in SUB},
                        "human": {f: np.array([x["_human"][f] for x in labs]) for f in SUB}})  # fmt: skip
        return out, n_lab, secs

    k_train = min(64, K)
    lab_tr, n_lab, lab_s = labelled(windows(train, a.label_stride), intent_query, k_train)
    print(f"training labels: {n_lab:,} candidates ({n_lab / lab_s:.0f}/s)", flush=True)

    def sel_data(items):
        return SelectionData(
            traj=torch.as_tensor(np.concatenate([p["res"].trajectories for p in items]), dtype=torch.float32),
            labels={
                f: torch.as_tensor(np.concatenate([p["labels"][f] for p in items]), dtype=torch.float32)
                for f in SUB
            },  # fmt: skip
            speed=torch.as_tensor(np.concatenate([p["win"].speed for p in items])),
            command=torch.as_tensor(np.concatenate([p["win"].command for p in items])),
            scene=torch.as_tensor(np.concatenate([p["tok"] for p in items])),
        )

    cut = max(1, len(lab_tr) // 10)
    scfg = ScorerConfig(scene_dim=vec.token_dim, width=64, depth=2, heads=4)
    t0 = time.perf_counter()
    scorer, s_info = train_scorer(sel_data(lab_tr[cut:]), sel_data(lab_tr[:cut]), cfg=scfg,
                                  tc=SelectionTrainConfig(epochs=(5, 3), batch_size=32, lr=(3e-4, 6e-5),
                                                          ego_lr=(1e-3, 2e-4)), progress=False)  # fmt: skip
    gate, g_info = train_gate(scorer, sel_data(lab_tr[cut:]), sel_data(lab_tr[:cut]), progress=False)
    sel_s = time.perf_counter() - t0
    # -- held-out evaluation -------------------------------------------------------------------
    te_w = windows(test, a.stride)
    lab_te, n_te, s_te = labelled(te_w, intent_query, K, exclude_own=False)
    cv = trajmem.ConstantVelocityProducer(enc)
    medoid = trajmem.MedoidProducer(mem)
    rows: dict[str, dict[str, list]] = {}

    def add(name, p, lab, chosen_traj):
        r = rows.setdefault(name, {"scene": [], "env": [], "ade1": [], **{f: [] for f in SUB}})
        m = len(lab["pdms"])
        r["scene"] += [p["scene"].name] * m
        r["env"] += [env_of[p["scene"].name]] * m
        for f in SUB:
            r[f] += list(np.asarray(lab[f], float))
        r["ade1"] += list(np.linalg.norm(chosen_traj[..., :2] - p["win"].future[..., :2], axis=-1).mean(-1))

    def pick(p, idx):
        b = np.arange(len(idx))
        return {f: p["labels"][f][b, idx] for f in SUB}, p["res"].trajectories[b, idx]

    def first(sc, times, res):
        labs = [ev.label_one(sc, int(t), res.trajectories[i, :1]) for i, t in enumerate(times)]
        return {f: np.array([x[f][0] for x in labs]) for f in SUB}, res.trajectories[:, 0]

    for p in lab_te:
        sc, times, w, res = p["scene"], p["times"], p["win"], p["res"]
        ctx = SelectionContext(speed=torch.as_tensor(w.speed), command=torch.as_tensor(w.command),
                               scene=torch.as_tensor(p["tok"]))  # fmt: skip
        s, fp = scorer.score(res, ctx), gate.failure_probability(res, ctx)
        add("medoid query, K=1", p, *first(sc, times, mem.search(medoid.produce(w), 1)))
        add("constant velocity, K=1", p, *first(sc, times, mem.search(cv.produce(w), 1)))
        zero = np.zeros(len(times), int)
        add("intent, K=1", p, *pick(p, zero))
        add("scorer, no gate", p, *pick(p, s.argmax(1)))
        add("gate, no scorer", p, *pick(p, trajmem.select(res, failure_probability=fp, tau=0.2).index))
        for kk in KS:
            if kk > K:
                continue
            sub = trajmem.SearchResult(
                ids=res.ids[:, :kk],
                scores=res.scores[:, :kk],
                trajectories=res.trajectories[:, :kk],
                rows=res.rows[:, :kk],
                fingerprint=res.fingerprint,
            )
            idx = trajmem.select(sub, scores=s[:, :kk], failure_probability=fp[:, :kk], tau=0.2).index
            add(f"full planner, K={kk}", p, *pick(p, idx))
        v = w.speed.astype(float)
        # ±2 m/s, widened to the K rows nearest in speed where fewer than K lie inside
        gap = np.sort(np.abs(speed0[None, :] - v[:, None]), axis=1)[:, K - 1]
        r = np.maximum(2.0, gap)
        win = mem.search(intent_query(w), K, where={"speed0": (v - r, v + r)})
        labs = [ev.label_one(sc, int(t), win.trajectories[i]) for i, t in enumerate(times)]
        wl = {f: np.stack([x[f] for x in labs]) for f in SUB}
        sw, fw = scorer.score(win, ctx), gate.failure_probability(win, ctx)
        idx = trajmem.select(win, scores=sw, failure_probability=fw, tau=0.2).index
        b = np.arange(len(idx))
        add("full planner, speed window ±2 m/s", p, {f: wl[f][b, idx] for f in SUB}, win.trajectories[b, idx])
        add("oracle-best candidate", p, *pick(p, p["labels"]["pdms"].argmax(1)))
        add("logged driver", p, p["human"], w.future)
    # -- tables ----------------------------------------------------------------------------------
    rng = np.random.default_rng(42)

    def table(mask_env=None):
        out = []
        for name, r in rows.items():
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
        tables[env or "pooled"] = table(env)
        print_table(tables[env or "pooled"], cols)
    # -- PDMS against K ----------------------------------------------------------------------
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
        ax.legend(fontsize=7)
        fig.tight_layout()
        plot = RESULTS / "sim_planner_pdms_vs_k.png"
        plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(plot, dpi=120)
        plt.close(fig)
    except ImportError:
        plot = None
    # -- closed loop -----------------------------------------------------------------------------
    cl_rows = []
    if a.closed_loop:
        drivers = {
            "constant-velocity retrieval": RetrievalDriver(
                RetrievalPlanner(cv, mem, k=1, exclude_column=None)
            ),
            "intent, K=1": RetrievalDriver(RetrievalPlanner(pred, mem, k=1, exclude_column=None)),
            "IDM/MOBIL (highway-env)": "idm",
        }
        for env in envs:
            seeds = [sc.meta["seed"] for sc in test if sc.meta["env"] == env][: a.closed_loop]
            for name, drv in drivers.items():
                eps = [drive(env, s, drv, duration_s=a.duration, name=name) for s in seeds]
                dist = sum(e.distance_m for e in eps)
                cl_rows.append({"env": env, "driver": name, "episodes": len(eps),
                                "collisions_per_km": sum(e.collisions for e in eps) / max(dist / 1000, 1e-9),
                                "offroad_s": float(np.mean([e.offroad_s for e in eps])),
                                "progress_m": float(np.mean([e.distance_m for e in eps])),
                                "uncomfortable_plans": float(np.mean([e.uncomfortable_plans for e in eps])),
                                "completion": float(np.mean([e.completed for e in eps]))})  # fmt: skip
        print("\nclosed loop")
        print_table(cl_rows, ["env", "driver", "episodes", "collisions_per_km", "offroad_s", "progress_m",
                              "uncomfortable_plans", "completion"])  # fmt: skip
    payload = {
        "tables": tables,
        "closed_loop": cl_rows,
        "train_scenes": len(train),
        "test_scenes": len(test),
        "memory": len(mem),
        "intent": ir.summary(),
        "intent_seconds": intent_s,
        "scorer": s_info,
        "gate": g_info,
        "selection_seconds": sel_s,
        "label_throughput": (n_lab + n_te) / max(lab_s + s_te, 1e-9),
        "plot": None if plot is None else str(plot),
        "seconds": time.perf_counter() - t_start,
        "args": vars(a),
    }
    write_json("bench_sim_planner", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
