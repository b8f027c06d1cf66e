"""The stages of ``benchmarks/bench_sim_planner.py``: the memories, the models (trained, or
reused from their checkpoints), the held-out table with every row, NAVSIM's own scorer on the
same candidates, transfer to nuScenes, the K plot, and closed loop."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import trajmem

from .scenes import SUB, Labeller, windows

KS = (1, 10, 50, 100, 200, 300)
#: The rows beyond the paper: the full planner whose gate also rejects candidates the safety
#: filter finds colliding with constant-velocity forecasts of the live agents.
SAFETY_ROW = "full planner + safety filter (beyond the paper)"
PAPER_TAU = 0.2
MODEL_NAMES = ("intent-history", "intent-scene", "vector-encoder", "scorer", "gate")


def head(res: Any, kk: int) -> Any:
    """``res`` restricted to its first ``kk`` candidates."""
    return trajmem.SearchResult(ids=res.ids[:, :kk], scores=res.scores[:, :kk],
                                trajectories=res.trajectories[:, :kk], rows=res.rows[:, :kk],
                                fingerprint=res.fingerprint)  # fmt: skip


def tau_from_validation(
    items: list[dict],
    scorer: Any,
    gate: Any,
    grid: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8),
) -> tuple[float, dict[float, float]]:
    """The gate threshold of best mean selected PDMS (scorer + gate) on labelled validation
    items — the paper's 0.2 assumes its gate's calibration; this gate is trained with a positive
    weight of 8, which moves its probabilities up. Returns ``(tau, {tau: PDMS})``."""
    scored = []
    for p in items:
        ctx = context(p)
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


def context(p: dict) -> Any:
    import torch

    from trajmem_models.scorer import SelectionContext

    w = p["win"]
    return SelectionContext(speed=torch.as_tensor(w.speed), command=torch.as_tensor(w.command),
                            scene=torch.as_tensor(p["tok"]))  # fmt: skip


# -- memories ---------------------------------------------------------------------------------
@dataclass
class Memories:
    """The training windows' memory (metadata ``log`` and ``speed0``, each row's initial speed
    in m/s) and its encoder, ``k`` (the table's K), and ``others`` (real windows, the nuPlan vocabulary) where
    ``data`` has them."""

    mem: Any
    enc: Any
    speed0: np.ndarray
    k: int
    others: dict[str, Any]


def build_memories(tr_w: list, enc: Any, k: int, data: Path) -> Memories:
    fut = np.concatenate([w.future for _, _, w in tr_w])
    speed0 = np.linalg.norm(fut[:, 0, :2], axis=1) / 0.5  # each row's initial speed (m/s)
    logs = np.concatenate([[sc.name] * len(t) for sc, t, _ in tr_w])
    mem = trajmem.TrajectoryMemory.build(fut, enc, metadata={"log": logs, "speed0": speed0}, progress=False)
    others = {}
    if (data / "real_windows.npz").exists():
        rw = trajmem.data.load_windows(data / "real_windows.npz")
        others["real windows"] = trajmem.TrajectoryMemory.build(rw.future, enc, progress=False)
    if (data / "vocab_nuplan_8192.npy").exists():
        vocab = trajmem.data.from_navsim_poses(np.load(data / "vocab_nuplan_8192.npy"))
        others["nuPlan vocabulary"] = trajmem.TrajectoryMemory.build(vocab, enc, progress=False)
    print(f"memory: {len(mem):,} training windows; others: {[(n, len(m)) for n, m in others.items()]}",
          flush=True)  # fmt: skip
    return Memories(mem, enc, speed0, min(k, len(mem)), others)


# -- retrieval and labels ---------------------------------------------------------------------
@dataclass
class Retrieval:
    """The scene-token predictor's retrievals and their labels: ``items`` are dicts of scene,
    times, windows, scene tokens, search result, labels and the logged driver's labels."""

    mems: Memories
    vec: Any
    pred: Any
    label: Labeller

    def tokens(self, sc: Any, times: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.vec.tokens(self.vec.featurize(sc, times)).numpy()

    def query(self, w: Any, tok: np.ndarray) -> Any:
        from trajmem_models.intent import IntentBatch

        return self.pred.produce(IntentBatch(history=w.history, command=w.command, scene=tok))

    def retrieve(self, items: list, k: int, exclude_own: bool = True) -> list[dict]:
        out = []
        for sc, times, w in items:
            tok = self.tokens(sc, times)
            excl = {"log": np.array([sc.name] * len(times))} if exclude_own else None
            out.append({"scene": sc, "times": times, "win": w, "tok": tok,
                        "res": self.mems.mem.search(self.query(w, tok), k, exclude=excl)})  # fmt: skip
        return out

    def with_labels(self, items: list[dict]) -> list[dict]:
        got = self.label([(p["scene"].name, p["times"], p["res"].trajectories) for p in items])
        for p, g in zip(items, got):
            p["labels"], p["human"] = g["labels"], g["human"]
        return items


# -- models -----------------------------------------------------------------------------------
@dataclass
class Models:
    """The vector scene encoder, both intent predictors, scorer, gate, the gate threshold chosen
    on validation (with its curve) and their training summaries."""

    vec: Any
    pred: Any
    pred_h: Any
    scorer: Any = None
    gate: Any = None
    tau: float = PAPER_TAU
    tau_curve: dict[float, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


def reusable(ckpt: Path) -> bool:
    """Whether ``ckpt`` holds a complete set of the benchmark's models."""
    return all((ckpt / x / "config.json").exists() for x in MODEL_NAMES)


def load_intent(ckpt: Path, enc: Any) -> Models:
    """The encoder and predictors saved in ``ckpt`` (and the run's summaries, if saved)."""
    from trajmem_models.intent import IntentPredictor
    from trajmem_models.vector_scene import VectorSceneEncoder

    print(f"reusing the models of {ckpt}", flush=True)
    vec = VectorSceneEncoder.load(ckpt / "vector-encoder")
    vec.eval()
    pred_h = IntentPredictor.load(ckpt / "intent-history", trajectory_fingerprint=enc.fingerprint)
    pred = IntentPredictor.load(ckpt / "intent-scene", trajectory_fingerprint=enc.fingerprint)
    run_file = ckpt / "run.json"
    run_info = json.loads(run_file.read_text()) if run_file.exists() else {}
    info = {
        "intent": run_info.get("intent", f"reused from {ckpt}"),
        "intent_history_only": run_info.get("intent_history_only", f"reused from {ckpt}"),
        "run": run_info,
    }
    return Models(vec, pred, pred_h, info=info)


def train_intent_models(tr_w: list, enc: Any, epochs: int, timing: dict[str, float]) -> Models:
    """Both intent predictors on every training window: history + command, and with scene
    tokens from a vector scene encoder trained end to end (a twentieth validates)."""
    from trajmem_models.intent import IntentConfig
    from trajmem_models.training import IntentSamples, IntentTrainConfig, VectorScenes, train_intent
    from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

    vec = VectorSceneEncoder(VectorSceneConfig(width=64, max_agents=16, max_lanes=24))
    t0 = time.perf_counter()
    feats = [vec.featurize(sc, times) for sc, times, _ in tr_w]
    agents = np.concatenate([f[0].numpy() for f in feats])
    lanes = np.concatenate([f[1].numpy() for f in feats])
    timing["featurize"] = time.perf_counter() - t0
    fut = np.concatenate([w.future for _, _, w in tr_w])
    hist = np.concatenate([w.history for _, _, w in tr_w])
    cmd = np.concatenate([w.command for _, _, w in tr_w])
    samples = IntentSamples(ids=[str(i) for i in range(len(hist))], history=hist, command=cmd, future=fut)
    n = len(hist)
    val_n = max(64, n // 20)
    order = np.random.default_rng(42).permutation(n)
    itc = IntentTrainConfig(lr=1e-3, epochs=epochs, batch_size=64, keep="best", amp="off")
    base = dict(trajectory_encoder=enc, train_config=itc, progress=True)
    t0 = time.perf_counter()
    cfg_h = IntentConfig.small(latent_dim=enc.latent_dim, use_images=False, width=64, depth=2, heads=4)
    ir_h = train_intent(samples, order[val_n:], order[:val_n], config=cfg_h, **base)
    timing["intent_history"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cfg_s = IntentConfig.small(latent_dim=enc.latent_dim, scene_dim=vec.token_dim, width=64, depth=2, heads=4)
    ir = train_intent(samples, order[val_n:], order[:val_n], config=cfg_s,
                      vector_scenes=VectorScenes(vec, agents, lanes), **base)  # fmt: skip
    timing["intent_scene"] = time.perf_counter() - t0
    vec.eval()
    print(
        f"intent (history): val cos {ir_h.initial_val_cos:.3f} -> {ir_h.best_val_cos:.3f}; "
        f"(+ scene, end to end): {ir.initial_val_cos:.3f} -> {ir.best_val_cos:.3f}",
        flush=True,
    )
    return Models(vec, ir.predictor, ir_h.predictor,
                  info={"intent": ir.summary(), "intent_history_only": ir_h.summary()})  # fmt: skip


def selection_data(items: list[dict]) -> Any:
    import torch

    from trajmem_models.scorer import SelectionData

    cat = np.concatenate
    return SelectionData(
        traj=torch.as_tensor(cat([p["res"].trajectories for p in items]), dtype=torch.float32),
        labels={f: torch.as_tensor(cat([p["labels"][f] for p in items]), dtype=torch.float32) for f in SUB},
        speed=torch.as_tensor(cat([p["win"].speed for p in items])),
        command=torch.as_tensor(cat([p["win"].command for p in items])),
        scene=torch.as_tensor(cat([p["tok"] for p in items])),
    )


def _validation_split(items: list[dict]) -> tuple[list[dict], int]:
    """The items shuffled (seed 42) and the size of the validation head: a tenth, drawn across
    every environment (the items are ordered by environment: a plain head would validate on
    highway scenes only)."""
    return [items[i] for i in np.random.default_rng(42).permutation(len(items))], max(1, len(items) // 10)


def train_selection(m: Models, r: Retrieval, lab_w: list, ckpt: Path, timing: dict[str, float]) -> None:
    """Scorer and gate on the built-in evaluator's labels of the predictor's own top-64 on the
    training scenes (as the paper does), the gate threshold chosen on their validation tenth;
    every model saved in ``ckpt`` (with ``run.json``)."""
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionTrainConfig,
        save_module,
        train_gate,
        train_scorer,
    )

    t0 = time.perf_counter()
    lab_tr = r.with_labels(r.retrieve(lab_w, min(64, r.mems.k)))
    timing["training_labels"] = time.perf_counter() - t0
    print(f"training labels: {r.label.n:,} candidates ({r.label.n / r.label.seconds:.0f}/s)", flush=True)
    lab_tr, cut = _validation_split(lab_tr)
    scfg = ScorerConfig(scene_dim=m.vec.token_dim, width=64, depth=2, heads=4)
    t0 = time.perf_counter()
    stc = SelectionTrainConfig(epochs=(5, 3), batch_size=32, lr=(3e-4, 6e-5), ego_lr=(1e-3, 2e-4))
    tr, va = selection_data(lab_tr[cut:]), selection_data(lab_tr[:cut])
    m.scorer, s_info = train_scorer(tr, va, cfg=scfg, tc=stc, progress=False)
    m.gate, g_info = train_gate(
        m.scorer, selection_data(lab_tr[cut:]), selection_data(lab_tr[:cut]), progress=False
    )
    timing["selection"] = time.perf_counter() - t0
    m.tau, m.tau_curve = tau_from_validation(lab_tr[:cut], m.scorer, m.gate)
    print(f"gate threshold from validation: tau = {m.tau} ({m.tau_curve})", flush=True)
    m.pred_h.save(ckpt / "intent-history")
    m.pred.save(ckpt / "intent-scene")
    m.vec.save(ckpt / "vector-encoder")
    save_module(m.scorer, ckpt / "scorer", {"config": asdict(scfg), "training": s_info})
    save_module(m.gate, ckpt / "gate", {"hidden": 256, "training": g_info})
    print(f"checkpoints: {ckpt}", flush=True)
    m.info.update(scorer=s_info, gate=g_info)
    run = {"intent": m.info["intent"], "intent_history_only": m.info["intent_history_only"], "tau": m.tau,
           "tau_curve": {str(k): v for k, v in m.tau_curve.items()}, "timing_s": dict(timing)}  # fmt: skip
    (ckpt / "run.json").write_text(json.dumps(run, default=str, indent=1))


def load_selection(m: Models, r: Retrieval, lab_w: list, ckpt: Path) -> None:
    """Scorer and gate from ``ckpt``; the threshold from its ``run.json``, or chosen again on
    the same validation items training chose it on."""
    from trajmem_models.scorer import load_gate, load_scorer

    m.scorer = load_scorer(ckpt / "scorer")
    m.gate = load_gate(ckpt / "gate", m.scorer)
    m.info["scorer"] = json.loads((ckpt / "scorer" / "config.json").read_text()).get("training", {})
    m.info["gate"] = json.loads((ckpt / "gate" / "config.json").read_text()).get("training", {})
    run_info = m.info.get("run", {})
    if "tau" in run_info:
        m.tau, m.tau_curve = run_info["tau"], {float(k): v for k, v in run_info["tau_curve"].items()}
    else:
        items, cut = _validation_split(r.retrieve(lab_w, min(64, r.mems.k)))
        m.tau, m.tau_curve = tau_from_validation(r.with_labels(items[:cut]), m.scorer, m.gate)
    print(f"gate threshold from validation: tau = {m.tau} ({m.tau_curve})", flush=True)


# -- the table --------------------------------------------------------------------------------
class Rows:
    """Per row name, per scene time: scene, environment, the sub-scores and minADE@1 of the
    trajectory a rule chose; and, per K, how often the gate rejected every candidate."""

    def __init__(self, env_of: dict[str, str]) -> None:
        self.env_of = env_of
        self.rows: dict[str, dict[str, list]] = {}
        self.gate_stats: dict[str, list] = {}  # fallbacks, share of candidates kept, scene times

    def add(self, name: str, p: dict, lab: dict, chosen_traj: np.ndarray) -> None:
        r = self.rows.setdefault(name, {"scene": [], "env": [], "ade1": [], **{f: [] for f in SUB}})
        m = len(lab["pdms"])
        r["scene"] += [p["scene"].name] * m
        r["env"] += [self.env_of.get(p["scene"].name, "nuscenes")] * m
        for f in SUB:
            r[f] += list(np.asarray(lab[f], float))
        r["ade1"] += list(np.linalg.norm(chosen_traj[..., :2] - p["win"].future[..., :2], axis=-1).mean(-1))


def safety_failures(scene: Any, times: np.ndarray, trajectories: np.ndarray) -> np.ndarray:
    """``(T, K)`` 1.0 where the safety filter rejects candidate ``k`` at scene time ``t``: its
    rollout, tracked from the logged ego state, meets a constant-velocity forecast of the agents
    observed at ``t`` (:func:`trajmem_models.safety.colliding`)."""
    from trajmem_models.safety import colliding, scene_agents

    out = np.zeros(trajectories.shape[:2])
    for i, t in enumerate(times):
        st = scene.ego_states[int(t)]
        out[i] = colliding(trajectories[i], scene_agents(scene, int(t)), speed=float(st[3]),
                           acceleration=float(st[5]), yaw_rate=float(st[9]))  # fmt: skip
    return out


def pick(lab: dict, res: Any, idx: np.ndarray) -> tuple[dict, np.ndarray]:
    b = np.arange(len(idx))
    return {f: lab[f][b, idx] for f in SUB}, res.trajectories[b, idx]


def planner_rows(
    items: list[dict],
    out: Rows,
    r: Retrieval,
    m: Models,
    *,
    ks: tuple[int, ...] = KS,
    windowed: bool = True,
    memories: dict[str, Any] | None = None,
    prefix: str = "",
) -> None:
    """Every row of the table for ``items`` (labelled retrievals of the scene-token predictor):
    medoid, constant velocity and history-only queries at K = 1, the scene-token predictor at
    K = 1, scorer without gate, gate without scorer, the full planner per K (the paper's τ and
    the validation's), a speed window, the other ``memories``, the oracle-best, the logged
    driver."""
    mems = r.mems
    mem, K = mems.mem, mems.k
    memories = mems.others if memories is None else memories
    cv, medoid = trajmem.ConstantVelocityProducer(r.mems.enc), trajmem.MedoidProducer(mem)
    from trajmem_models.intent import IntentBatch

    def choose(res: Any, ctx: Any) -> np.ndarray:
        """The full planner's choice among ``res``: scorer and gate (tau = 0.2)."""
        s, fp = m.scorer.score(res, ctx), m.gate.failure_probability(res, ctx)
        return trajmem.select(res, scores=s, failure_probability=fp, tau=PAPER_TAU).index

    for p in items:
        w, res = p["win"], p["res"]
        ctx = context(p)
        s, fp = m.scorer.score(res, ctx), m.gate.failure_probability(res, ctx)
        p["extra"] = {
            "medoid": mem.search(medoid.produce(w), 1),
            "cv": mem.search(cv.produce(w), 1),
            "intent_h": mem.search(m.pred_h.produce(IntentBatch(history=w.history, command=w.command)), 1),
        }
        if windowed:
            v = w.speed.astype(float)
            gap = np.sort(np.abs(mems.speed0[None, :] - v[:, None]), axis=1)[:, K - 1]
            rad = np.maximum(2.0, gap)  # ±2 m/s, widened to the K rows nearest in speed
            p["extra"]["window"] = mem.search(r.query(w, p["tok"]), K, where={"speed0": (v - rad, v + rad)})
        for name, other in memories.items():
            p["extra"][name] = other.search(r.query(w, p["tok"]), min(50, len(other)))
        p["fp"], p["s"], p["ctx"] = fp, s, ctx
    keys = list(items[0]["extra"]) if items else []
    got = {
        k: r.label([(p["scene"].name, p["times"], p["extra"][k].trajectories) for p in items]) for k in keys
    }
    for i, p in enumerate(items):
        res, lab, s, fp, w = p["res"], p["labels"], p["s"], p["fp"], p["win"]
        zero = np.zeros(len(p["times"]), int)
        ctx = p.pop("ctx")
        for key, name in (("medoid", "medoid query, K=1"), ("cv", "constant velocity, K=1"),
                          ("intent_h", "intent (history + command), K=1")):  # fmt: skip
            out.add(prefix + name, p, *pick(got[key][i]["labels"], p["extra"][key], zero))
        out.add(prefix + "intent (+ scene tokens), K=1", p, *pick(lab, res, zero))
        out.add(prefix + "scorer, no gate", p, *pick(lab, res, s.argmax(1)))
        gi = trajmem.select(res, failure_probability=fp, tau=PAPER_TAU).index
        out.add(prefix + "gate, no scorer", p, *pick(lab, res, gi))
        for kk in ks:
            if kk <= res.k:
                sel = trajmem.select(
                    head(res, kk), scores=s[:, :kk], failure_probability=fp[:, :kk], tau=PAPER_TAU
                )
                out.add(prefix + f"full planner, K={kk}", p, *pick(lab, res, sel.index))
                g = out.gate_stats.setdefault(prefix + f"K={kk}, tau=0.2", [0, 0.0, 0])
                g[0] += int(sel.fell_back.sum())
                g[1] += float((fp[:, :kk] <= PAPER_TAU).mean(1).sum())
                g[2] += len(sel.index)
        if m.tau != PAPER_TAU:
            gi = trajmem.select(res, failure_probability=fp, tau=m.tau).index
            out.add(prefix + f"gate, no scorer, tau={m.tau} (validation)", p, *pick(lab, res, gi))
            for kk in (50, res.k):
                sel = trajmem.select(
                    head(res, kk), scores=s[:, :kk], failure_probability=fp[:, :kk], tau=m.tau
                )
                out.add(
                    prefix + f"full planner, K={kk}, tau={m.tau} (validation)", p, *pick(lab, res, sel.index)
                )
        if "window" in got:
            wr = p["extra"]["window"]
            out.add(prefix + "full planner, speed window ±2 m/s", p, *pick(got["window"][i]["labels"], wr,
                                                                           choose(wr, ctx)))  # fmt: skip
        for name in memories:
            mr, ml = p["extra"][name], got[name][i]["labels"]
            out.add(prefix + f"intent, K=1, memory: {name}", p, *pick(ml, mr, zero))
            out.add(prefix + f"full planner, K={mr.k}, memory: {name}", p, *pick(ml, mr, choose(mr, ctx)))
            out.add(prefix + f"oracle-best of {mr.k}, memory: {name}", p, *pick(ml, mr, ml["pdms"].argmax(1)))
        fps = np.maximum(fp, safety_failures(p["scene"], p["times"], res.trajectories))
        sel = trajmem.select(res, scores=s, failure_probability=fps, tau=PAPER_TAU)
        out.add(prefix + f"{SAFETY_ROW}, K={res.k}", p, *pick(lab, res, sel.index))
        out.add(prefix + "oracle-best candidate", p, *pick(lab, res, lab["pdms"].argmax(1)))
        out.add(prefix + "logged driver", p, p["human"], w.future)
        p.pop("extra")


def table(rows: Rows, rng: np.random.Generator, env: str | None = None) -> list[dict]:
    """One line per row (of environment ``env``, or pooled): per-scene means, PDMS with a 95 %
    bootstrap interval over scenes (1,000 resamples from ``rng``), sub-scores, minADE@1."""
    out = []
    for name, r in rows.rows.items():
        scn = np.array(r["scene"])
        keep = np.ones(len(scn), bool) if env is None else np.array(r["env"]) == env
        names = np.unique(scn[keep])
        if not len(names):
            continue
        per_scene = {
            f: np.array([np.mean(np.array(r[f])[keep & (scn == s)]) for s in names]) for f in (*SUB, "ade1")
        }
        pd = per_scene["pdms"]
        boots = [pd[rng.integers(0, len(pd), len(pd))].mean() for _ in range(1000)]
        lo, hi = np.percentile(boots, [2.5, 97.5])
        out.append({"row": name, "PDMS": 100 * pd.mean(), "95% CI": f"{100 * lo:.1f}-{100 * hi:.1f}",
                    **{f.upper(): 100 * float(per_scene[f].mean()) for f in SUB if f != "pdms"},
                    "minADE@1": float(per_scene["ade1"].mean()), "scenes": len(names)})  # fmt: skip
    return out


# -- NAVSIM's own scorer, transfer ------------------------------------------------------------
def navsim_agreement(items: list[dict], n: int) -> dict[str, float]:
    """NAVSIM's scorer against the built-in labels on the first 32 candidates of ``n`` of the
    labelled ``items`` (its sources must be importable)."""
    import warnings

    from trajmem_models.labels.navsim_scorer import NavsimScorer

    t0 = time.perf_counter()
    picks = items[:: max(1, len(items) // n)][:n]
    eq: dict[str, list] = {f: [] for f in ("nc", "dac", "ttc", "c")}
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
    return {
        "candidates": n_nav,
        "scene_times": len(picks),
        **{f"{f}_equal": float(np.mean(v)) for f, v in eq.items()},
        "mean_abs_dpdms": float(np.mean(dp)),
        "max_abs_dpdms": float(np.max(dp)),
        "seconds": time.perf_counter() - t0,
    }


def transfer(r: Retrieval, m: Models, data: Path, workers: int, rng: np.random.Generator) -> list[dict]:
    """The same models on the seven real nuScenes scenes of ``data`` (every 10th eligible time;
    K = 1, 50, 300; the real-windows memory beside the training one). Replaces ``r.label`` by
    a labeller of those scenes (its counts carried on)."""
    from trajmem_models.labels import load_scenes

    real = load_scenes(data / "scenes_nuscenes_mini")
    r.label.pool.shutdown()
    done = (r.label.n, r.label.seconds)
    r.label = Labeller(
        {sc.name: str(data / "scenes_nuscenes_mini" / f"{sc.name}.npz") for sc in real}, workers
    )
    r.label.n, r.label.seconds = done
    items = r.with_labels(r.retrieve(windows(real, 10), r.mems.k, exclude_own=False))
    rows = Rows({})
    memories = {k: v for k, v in r.mems.others.items() if k == "real windows"}
    planner_rows(items, rows, r, m, ks=(1, 50, 300), windowed=False, memories=memories)
    return table(rows, rng)


def plot_k(tables: dict[str, list[dict]], envs: list[str], path: Path) -> Path | None:
    """The full planner's PDMS against K, pooled and per environment (None without matplotlib)."""
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        return None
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
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# -- closed loop ------------------------------------------------------------------------------
#: The closed-loop figures with their intervals (trajmem_models.sim.episodes.summarize).
CL_FIGURES = ("collisions_per_km", "collided", "offroad_s", "progress_m", "uncomfortable_plans", "completion",
              "route_completion", "fallback_plans")  # fmt: skip


def closed_loop_drivers(m: Models, r: Retrieval, k: int) -> dict[str, Any]:
    """The learned drivers of the closed loop: constant-velocity retrieval, the scene-token
    predictor at K = 1, the full planner at ``k`` and (beyond the paper) the full planner whose
    gate is the safety filter around the learned gate, with the paper's, the least-risk and the
    brake fallback (where every candidate collides: the least-risk path, braked until it touches
    nothing), and constant-velocity retrieval at ``k`` behind the safety filter alone."""
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.safety import SafetyFilter
    from trajmem_models.sim.closed_loop import RetrievalDriver, SceneRetrievalDriver

    mem = r.mems.mem
    cv = trajmem.ConstantVelocityProducer(r.mems.enc)

    def full(gate: Any, fallback: str = "ungated") -> Any:
        return RetrievalPlanner(
            m.pred,
            mem,
            k=k,
            scorer=m.scorer,
            gate=gate,
            tau=PAPER_TAU,
            exclude_column=None,
            fallback=fallback,
        )

    return {
        "constant-velocity retrieval": RetrievalDriver(RetrievalPlanner(cv, mem, k=1, exclude_column=None)),
        "intent (+ scene tokens), K=1": SceneRetrievalDriver(
            RetrievalPlanner(m.pred, mem, k=1, exclude_column=None), m.vec
        ),  # fmt: skip
        f"full planner, K={k}": SceneRetrievalDriver(full(m.gate), m.vec),
        f"{SAFETY_ROW}, K={k}": SceneRetrievalDriver(full(SafetyFilter(m.gate)), m.vec, safety=True),
        # where every candidate collides, the one whose first contact comes last (not the score)
        f"{SAFETY_ROW}, least-risk fallback, K={k}": SceneRetrievalDriver(
            full(SafetyFilter(m.gate), "least_risk"), m.vec, safety=True
        ),
        # where every candidate collides, the least-risk one's path, braked until nothing is touched
        f"{SAFETY_ROW}, brake fallback, K={k}": SceneRetrievalDriver(
            full(SafetyFilter(m.gate), "brake"), m.vec, safety=True
        ),
        f"constant-velocity retrieval + safety filter, brake fallback, K={k}": cv_behind_safety(
            cv, mem, k, "brake"
        ),
    }


def cv_behind_safety(cv: Any, mem: Any, k: int, fallback: str) -> Any:
    """Constant-velocity retrieval's top ``k`` behind the safety filter alone (τ = 0.2) with
    ``fallback`` where it rejects every candidate, as a scene driver that reads no scene
    tokens (needs no torch)."""
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.safety import SafetyFilter
    from trajmem_models.sim.closed_loop import SceneRetrievalDriver

    planner = RetrievalPlanner(
        cv, mem, k=k, gate=SafetyFilter(), tau=PAPER_TAU, fallback=fallback, exclude_column=None
    )
    return SceneRetrievalDriver(planner, None, safety=True)


Spec = tuple[str, int, "int | None"]  # an episode: environment, traffic seed, road seed


def closed_loop(m: Models, r: Retrieval, episodes: list[Spec], duration: float, periods: tuple[float, ...],
                k: int, strips_dir: Path,
                only: list[str] | None = None) -> tuple[list[dict], dict[str, str]]:  # fmt: skip
    """Every episode ``(env, traffic seed, road seed or None)`` driven by each learned driver
    (:func:`closed_loop_drivers`; with ``only``, those whose name contains one of its strings)
    and IDM/MOBIL, as :func:`drive_all`; the image strips of the full planner."""
    every = closed_loop_drivers(m, r, k)
    learned = {n: d for n, d in every.items() if not only or any(o in n for o in only)}
    if not learned:
        raise ValueError(f"no learned driver's name contains one of {only}: the drivers are {list(every)}")
    return drive_all(learned, episodes, duration, periods, strips_dir, every[f"full planner, K={k}"])


def drive_all(learned: dict[str, Any], episodes: list[Spec], duration: float, periods: tuple[float, ...],
              strips_dir: Path, strip_driver: Any = None) -> tuple[list[dict], dict[str, str]]:  # fmt: skip
    """Every episode ``(env, traffic seed, road seed or None)`` driven by each of the
    ``learned`` drivers replanning every ``periods`` seconds, by IDM/MOBIL at each of those
    control periods and at its native 0.1 s; one row per environment, driver and period with
    95 % intervals over episodes (:func:`trajmem_models.sim.episodes.summarize`), and an image
    strip of one episode of ``strip_driver`` per environment (none without one)."""
    from tqdm.auto import tqdm

    from trajmem_models.sim.closed_loop import drive
    from trajmem_models.sim.episodes import summarize

    runs: list[tuple[str, Any, dict]] = [("IDM/MOBIL (highway-env), native 0.1 s", "idm", {})]
    for period in periods:
        if abs(period - 0.1) > 1e-9:  # at 0.1 s IDM's own period: the native row
            runs += [(f"IDM/MOBIL (highway-env), {period:g} s", "idm", {"idm_period_s": period})]
        runs += [(f"{name}, {period:g} s", drv, {"replan_s": period}) for name, drv in learned.items()]
    rows, strips = [], {}
    envs = sorted({e for e, _, _ in episodes})
    bar = tqdm(total=len(episodes) * len(runs), desc="closed loop", unit="episode")
    for env in envs:
        mine = [(s, road) for e, s, road in episodes if e == env]
        for name, drv, kw in runs:
            eps = []
            for s, road in mine:
                eps.append(drive(env, s, drv, duration_s=duration, name=name, road_seed=road, **kw))
                bar.update()
            stats = summarize(eps)
            row: dict[str, Any] = {"env": env, "driver": name, "episodes": len(eps)}
            for f in CL_FIGURES:
                iv = stats[f]
                row[f] = None if iv is None else iv.mean
                row[f + "_ci"] = None if iv is None else [iv.lo, iv.hi]
            row["commands_lsr"] = "/".join(str(int(c)) for c in np.sum([e.commands for e in eps], axis=0))
            rows.append(row)
        if mine and strip_driver is not None:
            path = strip(env, mine[0][0], strip_driver, duration, strips_dir, mine[0][1])
            if path is not None:
                strips[env] = str(path)
    bar.close()
    return rows, strips


def with_intervals(row: dict) -> dict:
    """A closed-loop row for printing: each figure as ``mean [lo, hi]``."""
    out = {k: v for k, v in row.items() if not k.endswith("_ci")}
    for f in CL_FIGURES:
        if row.get(f) is not None:
            lo, hi = row[f + "_ci"]
            out[f] = f"{row[f]:.3g} [{lo:.3g}, {hi:.3g}]"
    return out


def plot_collisions(rows: list[dict], path: Path) -> Path | None:
    """Collisions per km with their 95 % intervals, per environment and driver (None without
    matplotlib)."""
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    envs = sorted({r["env"] for r in rows})
    drivers = list(dict.fromkeys(r["driver"] for r in rows))
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 0.32 * len(drivers) + 1.6), sharey=True)
    for axi, env in zip(np.atleast_1d(axes), envs):
        for y, drv in enumerate(drivers):
            got = [r for r in rows if r["env"] == env and r["driver"] == drv]
            if got:
                r = got[0]
                (lo, hi), x = r["collisions_per_km_ci"], r["collisions_per_km"]
                color = "tab:green" if drv.startswith("IDM") else "tab:blue"
                axi.errorbar(x, y, xerr=[[x - lo], [hi - x]], fmt="o", color=color, capsize=3)
        axi.set_title(env, fontsize=9)
        axi.set_xlabel("collisions per km (95 % CI)", fontsize=8)
        axi.set_yticks(range(len(drivers)))
        axi.set_yticklabels(drivers, fontsize=7)
        axi.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # long driver names: widen, do not clip
    plt.close(fig)
    return path


def strip(
    env: str, seed: int, driver: Any, duration: float, directory: Path, road_seed: int | None = None
) -> Path | None:
    """Six frames of one episode of ``driver`` as an image strip (None without matplotlib)."""
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from trajmem_models.sim.closed_loop import drive

    ep = drive(env, seed, driver, duration_s=duration, render=True, road_seed=road_seed)
    frames = ep.frames[:: max(1, len(ep.frames) // 6)][:6]
    fig, axes = plt.subplots(1, len(frames), figsize=(2.6 * len(frames), 2.2))
    for i, (axi, fr) in enumerate(zip(np.atleast_1d(axes), frames)):
        axi.imshow(fr)
        axi.set_axis_off()
        axi.set_title(f"t = {i * max(1, len(ep.frames) // 6) * 0.5:.1f} s", fontsize=8)
    fig.suptitle(
        f"{env}, seed {seed}{'' if road_seed is None else f', road {road_seed}'}: the full planner driving "
        f"(collided: {bool(ep.collisions)})",
        fontsize=9,
    )
    fig.tight_layout()
    path = directory / f"sim_closed_loop_{env}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
