"""The full retrieval planner on the seven nuScenes scenes, with the paper's ablations.

    python benchmarks/bench_planner.py            # ~10-15 min on 2 cores
    python benchmarks/bench_planner.py --stride 10 --steps 100   # a quick look

Seven folds, one per scene: that scene is validated, the next one (cyclically) chooses the
checkpoints, the other five train. Memory: the nuPlan vocabulary and every real window of
../shared/data (12,616 trajectories; no nuScenes log in it), Fourier keys. Labels: the built-in
PDM-style evaluator (trajmem_models.labels). Scene tokens: the vector scene encoder, frozen at
its seeded initialisation (random features: seven scenes are too few to train it jointly).
Scorer and gate learn from the labelled top-300 of the constant-velocity producer on the
training scenes; the planner retrieves with the intent predictor (trained on the same scenes,
vector scene tokens, history and command). Scene times: every ``--stride``-th eligible time
(2 s of history, 4 s of future). Reported per validation scene and pooled, with 95 % bootstrap
intervals over scene times (1,000 resamples, seed 42). Writes benchmarks/results/bench_planner.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SUB = ("nc", "dac", "ttc", "c", "ep", "pdms")


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem.producers import ConstantVelocityProducer, MedoidProducer
    from trajmem_models.cli import default_memory
    from trajmem_models.feature_cache import FeatureCache
    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.labels import PDMEvaluator, load_scenes
    from trajmem_models.labels.job import SceneWindows
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionContext,
        SelectionData,
        SelectionTrainConfig,
        train_gate,
        train_scorer,
    )
    from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.manual_seed(42)
    t_start = time.perf_counter()
    data = Path(a.data)
    scenes = load_scenes(data / "scenes_nuscenes_mini")
    ev = PDMEvaluator(scenes)
    mem, enc = default_memory(data)
    vec = VectorSceneEncoder(VectorSceneConfig(width=64, max_agents=16, max_lanes=24))
    cv, medoid = ConstantVelocityProducer(enc), MedoidProducer(mem)
    K = a.k

    per = []  # per scene: windows, tokens, cv candidates + labels, medoid and human labels
    label_s, n_labelled = 0.0, 0
    for sc in scenes:
        times = sc.eligible_times()[:: a.stride]
        win = SceneWindows(sc, times)
        with torch.no_grad():
            tok = vec.tokens(vec.featurize(sc, times)).numpy()
        res = mem.search(cv.produce(win), K)
        t0 = time.perf_counter()
        labs = [ev.label_one(sc, int(t), res.trajectories[i]) for i, t in enumerate(times)]
        med = [
            ev.label_one(sc, int(t), mem.search(medoid.produce(win), 1).trajectories[i])
            for i, t in enumerate(times)
        ]
        label_s += time.perf_counter() - t0
        n_labelled += len(times) * (K + 1)
        per.append(
            {
                "scene": sc,
                "times": times,
                "win": win,
                "tok": tok,
                "cv": res,
                "cv_labels": {f: np.stack([x[f] for x in labs]) for f in SUB},
                "human": {f: np.array([x["_human"][f] for x in labs]) for f in SUB},
                "medoid": {f: np.array([x[f][0] for x in med]) for f in SUB},
            }
        )
        print(f"{sc.name}: {len(times)} scene times labelled", flush=True)

    def sel_data(items, which="cv"):
        return SelectionData(
            traj=torch.as_tensor(np.concatenate([p[which].trajectories for p in items]), dtype=torch.float32),
            labels={
                f: torch.as_tensor(
                    np.concatenate([p[f"{which}_labels"][f] for p in items]), dtype=torch.float32
                )
                for f in SUB
            },
            speed=torch.as_tensor(np.concatenate([p["win"].speed for p in items])),
            command=torch.as_tensor(np.concatenate([p["win"].command for p in items])),
            scene=torch.as_tensor(np.concatenate([p["tok"] for p in items])),
        )

    rows: dict[str, dict[str, list]] = {}

    def add(name, scene_name, lab):
        r = rows.setdefault(name, {"scene": [], **{f: [] for f in SUB}})
        n = len(lab["pdms"])
        r["scene"] += [scene_name] * n
        for f in SUB:
            r[f] += list(np.asarray(lab[f], float))

    def pick(labels, idx):
        b = np.arange(len(idx))
        return {f: labels[f][b, idx] for f in SUB}

    fold_info = []
    for v in range(len(scenes)):
        val_p, sel_p = per[v], per[(v + 1) % len(scenes)]
        train_p = [p for i, p in enumerate(per) if i not in (v, (v + 1) % len(scenes))]
        name = val_p["scene"].name
        # intent predictor on vector scene tokens
        allp = train_p + [sel_p, val_p]
        ids = [f"{p['scene'].name}/{t}" for p in allp for t in p["times"]]
        cache = FeatureCache.from_arrays(
            ids,
            np.concatenate([p["tok"] for p in allp])[:, None],
            backbone=vec.identity,
            backbone_fingerprint=vec.fingerprint,
        )
        samples = IntentSamples(
            ids=ids,
            history=np.concatenate([p["win"].history for p in allp]),
            command=np.concatenate([p["win"].command for p in allp]),
            future=np.concatenate([p["win"].future for p in allp]),
        )
        n_tr = sum(len(p["times"]) for p in train_p)
        n_sel = len(sel_p["times"])
        tr_rows, sel_rows = np.arange(n_tr), np.arange(n_tr, n_tr + n_sel)
        val_rows = np.arange(n_tr + n_sel, len(ids))
        ir = train_intent(
            samples,
            tr_rows,
            sel_rows,
            trajectory_encoder=enc,
            cache=cache,
            config=IntentConfig.small(
                scene_dim=vec.token_dim, latent_dim=enc.latent_dim, width=64, depth=2, heads=4
            ),
            train_config=IntentTrainConfig(lr=1e-3, steps=a.steps, batch_size=32, eval_every=25, amp="off"),
            progress=False,
        )
        scene_tok = cache.get(val_rows, np.zeros(len(val_rows), np.int64))[0]
        q = ir.predictor.produce(
            IntentBatch(history=samples.history[val_rows], command=samples.command[val_rows], scene=scene_tok)
        )
        res = mem.search(q, K)
        t0 = time.perf_counter()
        labs = [
            ev.label_one(val_p["scene"], int(t), res.trajectories[i]) for i, t in enumerate(val_p["times"])
        ]
        label_s += time.perf_counter() - t0
        n_labelled += len(labs) * K
        il = {f: np.stack([x[f] for x in labs]) for f in SUB}
        # scorer and gate
        scfg = ScorerConfig(scene_dim=vec.token_dim, width=64, depth=2, heads=4)
        tc = SelectionTrainConfig(steps=a.steps, batch_size=8, eval_every=25)
        scorer, s_info = train_scorer(sel_data(train_p), sel_data([sel_p]), cfg=scfg, tc=tc, progress=False)
        gate, g_info = train_gate(
            scorer,
            sel_data(train_p),
            sel_data([sel_p]),
            tc=SelectionTrainConfig(steps=a.steps, batch_size=8, lr=3e-4, weight_decay=1e-3, eval_every=25),
            progress=False,
        )
        ctx = SelectionContext(
            speed=torch.as_tensor(val_p["win"].speed),
            command=torch.as_tensor(val_p["win"].command),
            scene=torch.as_tensor(val_p["tok"]),
        )
        s = scorer.score(res, ctx)
        p = gate.failure_probability(res, ctx)
        add("medoid query, K=1", name, val_p["medoid"])
        add("constant velocity, K=1", name, pick(val_p["cv_labels"], np.zeros(len(s), int)))
        add("intent (vector tokens), K=1", name, pick(il, np.zeros(len(s), int)))
        add("scorer, no gate", name, pick(il, s.argmax(1)))
        add("gate, no scorer", name, pick(il, trajmem.select(res, failure_probability=p, tau=0.2).index))
        for kk in (1, 50, 100, 200, 300):
            if kk > K:
                continue
            sub = trajmem.SearchResult(
                ids=res.ids[:, :kk],
                scores=res.scores[:, :kk],
                trajectories=res.trajectories[:, :kk],
                rows=res.rows[:, :kk],
                fingerprint=res.fingerprint,
            )
            idx = trajmem.select(sub, scores=s[:, :kk], failure_probability=p[:, :kk], tau=0.2).index
            add(f"full planner, K={kk}" if kk != K else "full planner", name, pick(il, idx))
        add("oracle-best candidate (K=300)", name, pick(il, il["pdms"].argmax(1)))
        add("logged human", name, val_p["human"])
        fold_info.append({"scene": name, "intent": ir.summary(), "scorer": s_info, "gate": g_info})
        print(
            f"fold {name}: intent val cos {ir.best_val_cos:.3f}, "
            f"scorer val {s_info['val_selected_pdms']:.3f}",
            flush=True,
        )

    rng = np.random.default_rng(42)
    table_rows, per_scene = [], []
    for rname, r in rows.items():
        pd = np.array(r["pdms"])
        boots = [pd[rng.integers(0, len(pd), len(pd))].mean() for _ in range(1000)]
        lo, hi = np.percentile(boots, [2.5, 97.5])
        table_rows.append(
            {
                "row": rname,
                "PDMS": 100 * pd.mean(),
                "95% CI": f"{100 * lo:.1f}-{100 * hi:.1f}",
                **{f.upper(): 100 * float(np.mean(r[f])) for f in SUB if f != "pdms"},
                "n": len(pd),
            }
        )
        sc_arr = np.array(r["scene"])
        per_scene.append(
            {"row": rname, **{sc.name: 100 * float(pd[sc_arr == sc.name].mean()) for sc in scenes}}
        )
    print(
        f"\nnuScenes mini, 7 folds by scene, stride {a.stride}, K = {K}; "
        f"labels: {n_labelled:,} candidates in "
        f"{label_s:.0f} s ({n_labelled / label_s:.0f} candidates/s)"
    )
    t1 = print_table(table_rows, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP", "n"])
    print("\nPDMS per validation scene")
    t2 = print_table(per_scene, ["row", *[sc.name for sc in scenes]])
    payload = {
        "rows": table_rows,
        "per_scene": per_scene,
        "folds": fold_info,
        "tables": [t1, t2],
        "label_throughput": n_labelled / label_s,
        "seconds": time.perf_counter() - t_start,
        "stride": a.stride,
        "k": K,
        "steps": a.steps,
    }
    write_json("bench_planner", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
