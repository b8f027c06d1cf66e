"""The built-in evaluator against NAVSIM's own scorer, on every eligible scene time of the seven
nuScenes scenes.

    python benchmarks/bench_navsim_agreement.py                 # every scene time, ~45 min on 2 cores
    python benchmarks/bench_navsim_agreement.py --stride 10     # a quick look

Candidates per scene time: the constant-velocity top-``k`` and the intent top-``k`` (an intent
predictor on history and command, trained here for ``--steps`` steps on the real windows of
../shared/data, none from nuScenes) of the default memory (nuPlan vocabulary + real windows,
Fourier keys); their union is labelled once by each evaluator (a candidate's labels do not
depend on the others: EP is paired with the reference). Reference: NAVSIM v2.2's
``PDMSimulator`` + ``PDMScorer`` through ``trajmem_models.labels.NavsimScorer`` (NAVSIM's sources
from ../shared/vendor). Reports, per sub-score, the share of candidates whose label is equal,
mean |ΔPDMS| and |ΔEPDMS|, where they differ (scene, time, memory id, both values), and each
evaluator's candidates per second (label time only, one process each, ``--workers`` processes
over scenes). Writes benchmarks/results/bench_navsim_agreement.json and a plot of ΔPDMS.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from _common import RESULTS, print_table, vendor_on_path, write_json  # the script folder is on sys.path

ROOT = Path(__file__).resolve().parents[1].parent / "shared"
DATA = ROOT / "data"
VENDOR = ROOT / "vendor"
BINARY = ("nc", "dac", "ddc", "tlc", "ttc", "lk", "c", "hc")
CONTINUOUS = ("ep", "pdms", "epdms")


def intent_producer(data: Path, steps: int):
    """A history-and-command intent predictor trained on the real windows (no nuScenes log)."""
    import torch

    import trajmem
    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.labels.job import command_of
    from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent

    torch.manual_seed(42)
    enc = trajmem.encoders.FourierEncoder()
    w = trajmem.data.load_windows(data / "real_windows.npz")
    cmd = np.array([command_of(f) for f in w.future])
    samples = IntentSamples([str(i) for i in range(len(w))], w.history, cmd, w.future)
    rows = np.random.default_rng(42).permutation(len(w))
    dim = enc.encode(w.future[:1]).shape[-1]
    res = train_intent(
        samples,
        rows[400:],
        rows[:400],
        trajectory_encoder=enc,
        config=IntentConfig.small(use_images=False, latent_dim=dim, dropout=0.0),
        train_config=IntentTrainConfig(lr=3e-4, steps=steps, batch_size=64, eval_every=100),
        progress=False,
    )
    pred = res.predictor

    class Producer:
        def produce(self, batch):
            return pred.produce(IntentBatch(batch.history, batch.command))

    return Producer(), res.best_val_cos


def label_scene(job: tuple) -> dict:
    """Both evaluators on every listed time of one scene (run in a worker process)."""
    data, vendor, name, times, cand_ids, trajectories = job
    vendor_on_path(vendor)
    from trajmem_models.labels import PDMEvaluator, load_scene
    from trajmem_models.labels.navsim_scorer import NavsimScorer

    scene = load_scene(data / "scenes_nuscenes_mini" / f"{name}.npz")
    ours, ref = PDMEvaluator([scene]), NavsimScorer([scene])
    out = {"ours": [], "navsim": [], "t_ours": 0.0, "t_navsim": 0.0, "n": 0}
    for t, traj in zip(times, trajectories):
        t0 = time.perf_counter()
        a = ours.label_one(scene, int(t), traj)
        t1 = time.perf_counter()
        b = ref.label_one(scene, int(t), traj)
        t2 = time.perf_counter()
        out["t_ours"] += t1 - t0
        out["t_navsim"] += t2 - t1
        out["n"] += len(traj)
        keep = BINARY + CONTINUOUS
        out["ours"].append({f: np.asarray(a[f], np.float64) for f in keep})
        out["navsim"].append({f: np.asarray(b[f], np.float64) for f in keep})
    out["name"], out["times"], out["ids"] = name, times, cand_ids
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--vendor", default=str(VENDOR))
    ap.add_argument("--stride", type=int, default=1, help="every stride-th eligible scene time")
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--steps", type=int, default=400, help="training steps of the intent predictor")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    data, vendor = Path(a.data), Path(a.vendor)
    if not (vendor / "navsim").is_dir():
        sys.exit(f"NAVSIM sources not found at {vendor / 'navsim'}")
    t_start = time.perf_counter()

    from trajmem.producers import ConstantVelocityProducer
    from trajmem_models.cli import default_memory
    from trajmem_models.labels import load_scenes
    from trajmem_models.labels.job import SceneWindows

    scenes = load_scenes(data / "scenes_nuscenes_mini")
    mem, enc = default_memory(data)
    cv = ConstantVelocityProducer(enc)
    intent, val_cos = intent_producer(data, a.steps)
    print(f"intent predictor: validation cosine {val_cos:.3f} after {a.steps} steps", flush=True)
    jobs, n_sets = [], 0
    for sc in scenes:
        times = sc.eligible_times()[:: a.stride]
        win = SceneWindows(sc, times)
        r_cv, r_in = mem.search(cv.produce(win), a.k), mem.search(intent.produce(win), a.k)
        ids = [np.union1d(r_cv.ids[i], r_in.ids[i]) for i in range(len(times))]
        jobs.append((data, vendor, sc.name, times, ids, [mem.trajectories[i] for i in ids]))
        n_sets += len(times)
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        results = list(pool.map(label_scene, jobs))

    cat = {side: {f: np.concatenate([x[f] for r in results for x in r[side]]) for f in BINARY + CONTINUOUS}
           for side in ("ours", "navsim")}  # fmt: skip
    rows = []
    for f in BINARY + CONTINUOUS:
        d = np.abs(cat["ours"][f] - cat["navsim"][f])
        rows.append(
            {
                "sub-score": f,
                "equal": float((d < 1e-6).mean()),
                "mean_abs_diff": float(d.mean()),
                "max_abs_diff": float(d.max()),
                "navsim_mean": float(cat["navsim"][f].mean()),
                "builtin_mean": float(cat["ours"][f].mean()),
            }
        )
    print_table(rows, ["sub-score", "equal", "mean_abs_diff", "max_abs_diff", "navsim_mean", "builtin_mean"])
    where = []
    for r in results:
        for t, ids, x, y in zip(r["times"], r["ids"], r["ours"], r["navsim"]):
            for f in BINARY + ("pdms",):
                for j in np.flatnonzero(np.abs(x[f] - y[f]) > 1e-6):
                    where.append({"scene": r["name"], "t": int(t), "id": int(ids[j]), "field": f,
                                  "builtin": float(x[f][j]), "navsim": float(y[f][j])})  # fmt: skip
    by_field = {f: sum(1 for w in where if w["field"] == f) for f in BINARY + ("pdms",)}
    print("disagreements per field:", by_field)
    if where:
        print_table(where[:20], ["scene", "t", "id", "field", "builtin", "navsim"])
    n = sum(r["n"] for r in results)
    speed = {
        "candidates": n,
        "scene_times": n_sets,
        "builtin_candidates_per_s": n / sum(r["t_ours"] for r in results),
        "navsim_candidates_per_s": n / sum(r["t_navsim"] for r in results),
    }
    speed["builtin_over_navsim"] = speed["builtin_candidates_per_s"] / speed["navsim_candidates_per_s"]
    print_table([speed], list(speed))
    dp = cat["ours"]["pdms"] - cat["navsim"]["pdms"]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.hist(dp, bins=np.linspace(-1, 1, 81), log=True, color="tab:blue")
        ax.set_xlabel("PDMS (built-in) − PDMS (NAVSIM)")
        ax.set_ylabel("candidates")
        ax.set_title(f"{n:,} candidates, {n_sets} scene times: mean |Δ| {np.abs(dp).mean():.2g}")
        fig.tight_layout()
        RESULTS.mkdir(parents=True, exist_ok=True)
        fig.savefig(RESULTS / "navsim_agreement.png", dpi=120)
        print(f"wrote {RESULTS / 'navsim_agreement.png'}")
    except ImportError:  # pragma: no cover - matplotlib is a core dependency today
        pass
    payload = {
        "config": vars(a) | {"intent_val_cos": val_cos},
        "agreement": rows,
        "disagreements_per_field": by_field,
        "disagreements": where[:500],
        "speed": speed,
        "seconds": time.perf_counter() - t_start,
    }
    write_json("bench_navsim_agreement", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
