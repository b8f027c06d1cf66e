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


class Rows:
    """Per row name, per scene time: the scene and the sub-scores of the chosen trajectory."""

    def __init__(self) -> None:
        self.rows: dict[str, dict[str, list]] = {}

    def add(self, name: str, scene_name: str, lab: dict) -> None:
        r = self.rows.setdefault(name, {"scene": [], **{f: [] for f in SUB}})
        r["scene"] += [scene_name] * len(lab["pdms"])
        for f in SUB:
            r[f] += list(np.asarray(lab[f], float))


def pick(labels: dict, idx: np.ndarray) -> dict:
    b = np.arange(len(idx))
    return {f: labels[f][b, idx] for f in SUB}


class Labels:
    """The built-in evaluator over the scenes, counting candidates and seconds."""

    def __init__(self, scenes: list) -> None:
        from trajmem_models.labels import PDMEvaluator

        self.ev, self.seconds, self.n = PDMEvaluator(scenes), 0.0, 0

    def __call__(self, sc, times: np.ndarray, trajectories: np.ndarray) -> list[dict]:
        """Labels of ``trajectories (len(times), M, 8, 3)`` at each time of ``sc``."""
        t0 = time.perf_counter()
        labs = [self.ev.label_one(sc, int(t), trajectories[i]) for i, t in enumerate(times)]
        self.seconds += time.perf_counter() - t0
        self.n += len(times) * trajectories.shape[1]
        return labs


def scene_items(scenes: list, mem, enc, vec, label: Labels, stride: int, k: int) -> list[dict]:
    """Per scene: windows, (frozen) vector scene tokens, the constant-velocity top-``k`` and
    its labels, the medoid query's and the logged driver's labels."""
    import torch

    from trajmem.producers import ConstantVelocityProducer, MedoidProducer
    from trajmem_models.labels.job import SceneWindows

    cv, medoid = ConstantVelocityProducer(enc), MedoidProducer(mem)
    per = []
    for sc in scenes:
        times = sc.eligible_times()[::stride]
        win = SceneWindows(sc, times)
        with torch.no_grad():
            tok = vec.tokens(vec.featurize(sc, times)).numpy()
        res = mem.search(cv.produce(win), k)
        labs = label(sc, times, res.trajectories)
        med = label(sc, times, mem.search(medoid.produce(win), 1).trajectories)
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
    return per


def selection_data(items: list[dict]):
    """The constant-velocity candidate sets of ``items`` and their labels."""
    import torch

    from trajmem_models.scorer import SelectionData

    cat = np.concatenate
    return SelectionData(
        traj=torch.as_tensor(cat([p["cv"].trajectories for p in items]), dtype=torch.float32),
        labels={
            f: torch.as_tensor(cat([p["cv_labels"][f] for p in items]), dtype=torch.float32) for f in SUB
        },
        speed=torch.as_tensor(cat([p["win"].speed for p in items])),
        command=torch.as_tensor(cat([p["win"].command for p in items])),
        scene=torch.as_tensor(cat([p["tok"] for p in items])),
    )


def fold(per: list[dict], v: int, mem, enc, vec, label: Labels, rows: Rows, steps: int, k: int) -> dict:
    """Scene ``v`` validates, the next one chooses checkpoints, the rest train: the intent
    predictor (vector tokens) retrieves the top-``k`` for the validation scene, scorer and gate
    (trained on the training scenes' constant-velocity sets) choose; every row is added."""
    import torch

    from trajmem_models.feature_cache import FeatureCache
    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionContext,
        SelectionTrainConfig,
        train_gate,
        train_scorer,
    )
    from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent

    n_sc = len(per)
    val_p, sel_p = per[v], per[(v + 1) % n_sc]
    train_p = [p for i, p in enumerate(per) if i not in (v, (v + 1) % n_sc)]
    name = val_p["scene"].name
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
    n_tr, n_sel = sum(len(p["times"]) for p in train_p), len(sel_p["times"])
    tr_rows, sel_rows, val_rows = (
        np.arange(n_tr),
        np.arange(n_tr, n_tr + n_sel),
        np.arange(n_tr + n_sel, len(ids)),
    )
    icfg = IntentConfig.small(scene_dim=vec.token_dim, latent_dim=enc.latent_dim, width=64, depth=2, heads=4)
    itc = IntentTrainConfig(lr=1e-3, steps=steps, batch_size=32, eval_every=25, amp="off")
    ir = train_intent(
        samples,
        tr_rows,
        sel_rows,
        trajectory_encoder=enc,
        cache=cache,
        config=icfg,
        train_config=itc,
        progress=False,
    )
    scene_tok = cache.get(val_rows, np.zeros(len(val_rows), np.int64))[0]
    batch = IntentBatch(history=samples.history[val_rows], command=samples.command[val_rows], scene=scene_tok)
    res = mem.search(ir.predictor.produce(batch), k)
    labs = label(val_p["scene"], val_p["times"], res.trajectories)
    il = {f: np.stack([x[f] for x in labs]) for f in SUB}
    scfg = ScorerConfig(scene_dim=vec.token_dim, width=64, depth=2, heads=4)
    tc = SelectionTrainConfig(steps=steps, batch_size=8, eval_every=25)
    scorer, s_info = train_scorer(
        selection_data(train_p), selection_data([sel_p]), cfg=scfg, tc=tc, progress=False
    )
    gtc = SelectionTrainConfig(steps=steps, batch_size=8, lr=3e-4, weight_decay=1e-3, eval_every=25)
    gate, g_info = train_gate(
        scorer, selection_data(train_p), selection_data([sel_p]), tc=gtc, progress=False
    )
    w = val_p["win"]
    ctx = SelectionContext(
        speed=torch.as_tensor(w.speed),
        command=torch.as_tensor(w.command),
        scene=torch.as_tensor(val_p["tok"]),
    )
    s, p = scorer.score(res, ctx), gate.failure_probability(res, ctx)
    zero = np.zeros(len(s), int)
    rows.add("medoid query, K=1", name, val_p["medoid"])
    rows.add("constant velocity, K=1", name, pick(val_p["cv_labels"], zero))
    rows.add("intent (vector tokens), K=1", name, pick(il, zero))
    rows.add("scorer, no gate", name, pick(il, s.argmax(1)))
    rows.add("gate, no scorer", name, pick(il, trajmem.select(res, failure_probability=p, tau=0.2).index))
    for kk in (1, 50, 100, 200, 300):
        if kk > k:
            continue
        sub = trajmem.SearchResult(
            ids=res.ids[:, :kk],
            scores=res.scores[:, :kk],
            trajectories=res.trajectories[:, :kk],
            rows=res.rows[:, :kk],
            fingerprint=res.fingerprint,
        )
        idx = trajmem.select(sub, scores=s[:, :kk], failure_probability=p[:, :kk], tau=0.2).index
        rows.add(f"full planner, K={kk}" if kk != k else "full planner", name, pick(il, idx))
    rows.add("oracle-best candidate (K=300)", name, pick(il, il["pdms"].argmax(1)))
    rows.add("logged human", name, val_p["human"])
    print(
        f"fold {name}: intent val cos {ir.best_val_cos:.3f}, scorer val {s_info['val_selected_pdms']:.3f}",
        flush=True,
    )
    return {"scene": name, "intent": ir.summary(), "scorer": s_info, "gate": g_info}


def summary(rows: Rows, scenes: list) -> tuple[list[dict], list[dict]]:
    """Pooled rows with 95 % bootstrap intervals over scene times (1,000 resamples, seed 42),
    and PDMS per validation scene."""
    rng = np.random.default_rng(42)
    table_rows, per_scene = [], []
    for rname, r in rows.rows.items():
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
    return table_rows, per_scene


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem_models.cli import default_memory
    from trajmem_models.labels import load_scenes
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
    label = Labels(scenes)
    mem, enc = default_memory(data)
    vec = VectorSceneEncoder(VectorSceneConfig(width=64, max_agents=16, max_lanes=24))
    per = scene_items(scenes, mem, enc, vec, label, a.stride, a.k)
    rows = Rows()
    folds = [fold(per, v, mem, enc, vec, label, rows, a.steps, a.k) for v in range(len(scenes))]
    table_rows, per_scene = summary(rows, scenes)
    print(
        f"\nnuScenes mini, 7 folds by scene, stride {a.stride}, K = {a.k}; labels: {label.n:,} candidates in "
        f"{label.seconds:.0f} s ({label.n / label.seconds:.0f} candidates/s)"
    )
    t1 = print_table(table_rows, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP", "n"])
    print("\nPDMS per validation scene")
    t2 = print_table(per_scene, ["row", *[sc.name for sc in scenes]])
    payload = {
        "rows": table_rows,
        "per_scene": per_scene,
        "folds": folds,
        "tables": [t1, t2],
        "label_throughput": label.n / label.seconds,
        "seconds": time.perf_counter() - t_start,
        "stride": a.stride,
        "k": a.k,
        "steps": a.steps,
    }
    write_json("bench_planner", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
