"""The stages of the selection protocol (``benchmarks/bench_selection.py``): intent predictors
(final and per fold), labelled candidate pools, the two recipes' scorers and gates, every
choice on validation, the test rows once, paired differences, plots."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import trajmem

from .scenes import SUB, Labeller, windows

KS = (1, 10, 50, 100, 200, 300)
#: the rows of the cross-fit recipe whose scorer also reads the candidates' geometry
GEO = "cross-fit + geometry"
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


def head(res: Any, kk: int, cand: np.ndarray | None = None) -> Any:
    """The search result ``res`` restricted to its first ``kk`` candidates (or to ``cand``)."""
    from trajmem.result import SearchResult

    pick = slice(None, kk) if cand is None else cand
    return SearchResult(ids=res.ids[:, pick], scores=res.scores[:, pick], rows=res.rows[:, pick],
                        trajectories=res.trajectories[:, pick], fingerprint=res.fingerprint)  # fmt: skip


# -- intent predictors ------------------------------------------------------------------------
@dataclass
class IntentFitter:
    """Trains intent predictors (each with its vector scene encoder, end to end) on the training
    windows of a set of scenes: the final one on every scene, and one per cross-fitting fold."""

    tr_w: list
    enc: Any
    logs: np.ndarray
    epochs: int
    vcfg: Any = None
    infos: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        from trajmem_models.intent import IntentConfig
        from trajmem_models.training import IntentSamples, IntentTrainConfig
        from trajmem_models.vector_scene import VectorSceneConfig, VectorSceneEncoder

        self.vcfg = self.vcfg or VectorSceneConfig(width=64, max_agents=16, max_lanes=24)
        feat = VectorSceneEncoder(self.vcfg)
        feats = [feat.featurize(sc, t) for sc, t, _ in self.tr_w]
        self.agents = np.concatenate([f[0].numpy() for f in feats])
        self.lanes = np.concatenate([f[1].numpy() for f in feats])
        fut = np.concatenate([w.future for _, _, w in self.tr_w])
        self.samples = IntentSamples(
            ids=[str(i) for i in range(len(fut))],
            history=np.concatenate([w.history for _, _, w in self.tr_w]),
            command=np.concatenate([w.command for _, _, w in self.tr_w]),
            future=fut,
        )
        self.icfg = IntentConfig.small(
            latent_dim=self.enc.latent_dim, scene_dim=self.vcfg.width, width=64, depth=2, heads=4
        )
        self.itc = IntentTrainConfig(lr=1e-3, epochs=self.epochs, batch_size=64, keep="best", amp="off")

    def fit(self, names: list[str]) -> tuple[Any, Any, dict]:
        """``(predictor, scene encoder, summary)`` trained on the windows of scenes ``names``
        (a twentieth of them validates)."""
        import torch

        from trajmem_models.training import VectorScenes, train_intent
        from trajmem_models.vector_scene import VectorSceneEncoder

        rows = np.flatnonzero(np.isin(self.logs, list(names)))
        rng = np.random.default_rng(42)
        own = sorted(set(self.logs[rows]))
        val_scenes = set(rng.permutation(own)[: max(1, len(own) // 20)])
        is_val = np.isin(self.logs[rows], list(val_scenes))
        torch.manual_seed(42)
        vec = VectorSceneEncoder(self.vcfg)
        ir = train_intent(
            self.samples, rows[~is_val], rows[is_val], config=self.icfg, trajectory_encoder=self.enc,
            vector_scenes=VectorScenes(vec, self.agents, self.lanes), train_config=self.itc, progress=True,
        )  # fmt: skip
        vec.eval()
        return ir.predictor, vec, ir.summary()

    def fit_fold(self, names: list[str]) -> tuple[Any, Any]:
        """A fold's predictor and encoder (its summary kept in :attr:`infos`)."""
        p, v, info = self.fit(names)
        self.infos.append(info)
        return p, v


# -- candidate sets ---------------------------------------------------------------------------
@dataclass
class Pools:
    """Labelled candidate sets ("items": scene, times, windows, scene tokens, search result,
    labels, the logged driver's labels) from the memory ``mem`` with the final predictor
    ``model = (predictor, scene encoder)``."""

    mem: Any
    model: tuple[Any, Any]
    label: Labeller
    k: int

    @staticmethod
    def tokens(vec: Any, sc: Any, times: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return vec.tokens(vec.featurize(sc, times)).numpy()

    def retrieve(self, model: tuple[Any, Any], sc: Any, times: np.ndarray, w: Any, k: int, exclude_own: bool):
        from trajmem_models.intent import IntentBatch

        p, v = model
        q = p.produce(IntentBatch(history=w.history, command=w.command, scene=self.tokens(v, sc, times)))
        excl = {"log": np.array([sc.name] * len(times))} if exclude_own else None
        return self.mem.search(q, k, exclude=excl)

    def item(self, sc: Any, times: np.ndarray, w: Any, res: Any, cand: np.ndarray | None = None) -> dict:
        """A candidate set: the search result (or its candidates ``cand``) and its context (the
        geometry's features are computed once per candidate, whatever K scores them)."""
        from trajmem_models.scorer.geometry import GeometryContext

        if cand is not None:
            res = head(res, 0, cand)
        return {
            "scene": sc,
            "times": times,
            "win": w,
            "tok": self.tokens(self.model[1], sc, times),
            "res": res,
            "geo": GeometryContext.of(sc, times),
        }

    def labelled(self, items: list[dict]) -> list[dict]:
        got = self.label([(p["scene"].name, p["times"], p["res"].trajectories) for p in items])
        for p, g in zip(items, got):
            p["labels"], p["human"] = g["labels"], g["human"]
        return items

    def evaluated(self, scene_list: list, stride: int) -> list[dict]:
        """The final predictor's top-K at every ``stride``-th time of ``scene_list``, labelled."""
        return self.labelled(
            [self.item(sc, t, w, self.retrieve(self.model, sc, t, w, self.k, False)) for sc, t, w in
             windows(scene_list, stride)]
        )  # fmt: skip

    def of_producer(self, producer: Any, scene_list: list, stride: int) -> list[dict]:
        """Another query's top-K (constant velocity, the medoid) at the same times, labelled."""
        return self.labelled(
            [self.item(sc, t, w, self.mem.search(producer.produce(w), self.k)) for sc, t, w in
             windows(scene_list, stride)]
        )  # fmt: skip


def training_pools(
    pools: Pools, fitter: IntentFitter, lab_w: list, folds: int, train_candidates: int
) -> tuple[list[dict], list[dict]]:
    """The two recipes' training sets: ``paper`` (the final predictor's own top-64 on its
    training scenes) and ``cross-fit`` (fold predictors' top-K on the scenes they did not train
    on, ``train_candidates`` of each drawn one per rank stratum), both labelled."""
    from trajmem_models.protocol import cross_fit, cross_fit_folds

    k_paper = min(64, pools.k)
    paper = pools.labelled(
        [pools.item(sc, t, w, pools.retrieve(pools.model, sc, t, w, k_paper, True)) for sc, t, w in lab_w]
    )
    by_name = {sc.name: (sc, t, w) for sc, t, w in lab_w}
    rng = np.random.default_rng(42)

    def pool(model: tuple[Any, Any], name: str) -> dict:
        sc, t, w = by_name[name]
        res = pools.retrieve(model, sc, t, w, pools.k, True)
        return pools.item(sc, t, w, res, strata(pools.k, train_candidates, rng))

    cf = cross_fit(list(by_name), cross_fit_folds(list(by_name), folds), fitter.fit_fold, pool)
    return paper, pools.labelled([cf[n] for n in by_name])


# -- the scorers and gates --------------------------------------------------------------------
def selection_data(items: list[dict]) -> Any:
    """The :class:`~trajmem_models.scorer.SelectionData` of labelled items (with ``l2``)."""
    import torch

    from trajmem_models.scorer import SelectionData, imitation_distances

    cat = np.concatenate
    data = SelectionData(
        traj=torch.as_tensor(cat([p["res"].trajectories for p in items]), dtype=torch.float32),
        labels={f: torch.as_tensor(cat([p["labels"][f] for p in items]), dtype=torch.float32) for f in SUB},
        speed=torch.as_tensor(cat([p["win"].speed for p in items])),
        command=torch.as_tensor(cat([p["win"].command for p in items])),
        scene=torch.as_tensor(cat([p["tok"] for p in items])),
        prior=torch.as_tensor(cat([p["res"].scores for p in items]), dtype=torch.float32),
        geometry=torch.as_tensor(cat([p["geo"].features(p["res"].trajectories) for p in items])),
    )
    data.labels["l2"] = imitation_distances(data.traj, torch.as_tensor(cat([p["win"].future for p in items])))
    return data


def split_items(items: list[dict]) -> tuple[Any, Any]:
    """Training and checkpoint-validation data: a tenth of the items, across environments."""
    perm = np.random.default_rng(42).permutation(len(items))
    cut = max(1, len(items) // 10)
    return selection_data([items[i] for i in perm[cut:]]), selection_data([items[i] for i in perm[:cut]])


@dataclass
class Models:
    """The two recipes' trained models and their training summaries."""

    scorer_paper: Any
    gate_paper: Any
    scorer_cf: Any
    gate_cf: Any
    gate_nd: Any
    scorer_geo: Any
    gate_geo: Any
    info: dict[str, dict]


def train_models(paper_items: list[dict], cf_items: list[dict], scene_dim: int, steps: int | None) -> Models:
    """The paper's decoder scorer and attending gate (positive weight 8, τ-selected) on its
    pools; the cross-fit single-head scorer (prior, imitation) and two per-candidate, unbiased
    gates (DAC; NC + DAC) kept at their best validation log-loss (thresholds come later, on
    validation, after calibration); and the cross-fit recipe once more with the candidates'
    geometry as a scorer input (``ScorerConfig(geometry=True)``, beyond the paper) and its DAC
    gate."""
    from trajmem_models.scorer import ScorerConfig, SelectionTrainConfig, train_gate, train_scorer
    from trajmem_models.scorer.training import GATE_TRAIN

    stc = SelectionTrainConfig(
        epochs=(5, 3), batch_size=32, lr=(3e-4, 6e-5), ego_lr=(1e-3, 2e-4), steps=steps
    )
    gtc = replace(GATE_TRAIN, steps=steps)
    tr_p, va_p = split_items(paper_items)
    paper_cfg = ScorerConfig(scene_dim=scene_dim, width=64, depth=2, heads=4)
    sc_paper, s_paper = train_scorer(tr_p, va_p, cfg=paper_cfg, tc=stc, progress=False)
    g_paper, gi_paper = train_gate(sc_paper, tr_p, va_p, tc=gtc, progress=False)
    tr_c, va_c = split_items(cf_items)
    cfg_c = ScorerConfig(scene_dim=scene_dim, width=64, layout="single-head", prior=True, imitation=True)
    sc_cf, s_cf = train_scorer(tr_c, va_c, cfg=cfg_c, tc=stc, progress=False)
    unbiased = {
        "across_candidates": False,
        "pos_weight": 1.0,
        "select": "log_loss",
        "tc": gtc,
        "progress": False,
    }
    g_cf, gi_cf = train_gate(sc_cf, tr_c, va_c, **unbiased)
    g_nd, gi_nd = train_gate(sc_cf, tr_c, va_c, target="nc+dac", **unbiased)
    sc_geo, s_geo = train_scorer(tr_c, va_c, cfg=replace(cfg_c, geometry=True), tc=stc, progress=False)
    g_geo, gi_geo = train_gate(sc_geo, tr_c, va_c, **unbiased)
    info = {"scorer_paper": s_paper, "gate_paper": gi_paper, "scorer_cross_fit": s_cf,
            "gate_cross_fit": gi_cf, "gate_cross_fit_nc_dac": gi_nd, "scorer_geometry": s_geo,
            "gate_geometry": gi_geo}  # fmt: skip
    return Models(sc_paper, g_paper, sc_cf, g_cf, g_nd, sc_geo, g_geo, info)


def context(p: dict) -> Any:
    import torch

    from trajmem_models.scorer import SelectionContext

    w = p["win"]
    return SelectionContext(speed=torch.as_tensor(w.speed), command=torch.as_tensor(w.command),
                            scene=torch.as_tensor(p["tok"]), geometry=p["geo"])  # fmt: skip


def predictions(items: list[dict], kk: int, m: Models) -> list[dict]:
    """Per item, the models' outputs on its top-``kk`` set (scored anew: the paper's models
    attend across the set)."""
    out = []
    for p in items:
        r, c = head(p["res"], kk), context(p)
        out.append(
            {
                "res": r,
                "paper_s": m.scorer_paper.score(r, c),
                "paper_fp": m.gate_paper.failure_probability(r, c),
                "cf_m": m.scorer_cf.metric_probabilities(r, c),
                "cf_fp": m.gate_cf.failure_probability(r, c),
                "nd_fp": m.gate_nd.failure_probability(r, c),
                "geo_m": m.scorer_geo.metric_probabilities(r, c),
                "geo_fp": m.gate_geo.failure_probability(r, c),
            }
        )
    return out


def failed(items: list[dict], target: str) -> np.ndarray:
    """The gate's positives ``(n,)`` of every labelled candidate of ``items``, flattened."""
    import torch

    from trajmem_models.scorer import failures

    return np.concatenate(
        [failures({f: torch.as_tensor(p["labels"][f]) for f in SUB}, target).numpy().ravel() for p in items]
    )


# -- choices on validation --------------------------------------------------------------------
def cf_choice(o: dict, setting: tuple, fp: np.ndarray | None = None, key: str = "cf") -> np.ndarray:
    """The choice per query of a cross-fit recipe (``key``: ``"cf"``, or ``"geo"`` with the
    geometry): the fused score with ``setting = ((weights, λ, T), τ)``, gated by failure
    probabilities ``fp``, the least risky when all are rejected."""
    (w, lam, temp), tau = setting
    s = trajmem.gating.fuse_scores(o[f"{key}_m"], w, o["res"].scores, prior_weight=lam, temperature=temp)
    return trajmem.select(o["res"], scores=s, failure_probability=fp, tau=tau, fallback="least_risk").index


def mean_pdms(items: list[dict], outs: list[dict], choose: Any) -> float:
    """Mean true PDMS of the candidates ``choose(out)`` picks."""
    picked = [p["labels"]["pdms"][np.arange(len(p["times"])), choose(o)] for p, o in zip(items, outs)]
    return float(np.mean(np.concatenate(picked)))


@dataclass
class Choices:
    """Everything chosen on validation for a cross-fit recipe (``key``): the Platt scalings of
    its gates, the fusion setting, the thresholds; ECEs and the reliability inputs. The ``"cf"``
    recipe also has the NC + DAC gate (``platt_nd``, ``tau_nd``) and, in ``geometry``, the
    choices of the recipe with the geometry (``"geo"``)."""

    platt: Any
    platt_nd: Any
    fusion: Any
    tau: Any
    tau_nd: Any
    ece: dict[str, float]
    reliability: dict[str, tuple[np.ndarray, np.ndarray]]
    key: str = "cf"
    geometry: Any = None

    def calibrate(self, outs: list[dict]) -> list[dict]:
        """``outs`` with calibrated failure probabilities (``<key>_fp_cal``, ``nd_fp_cal``)."""
        for o in outs:
            o[f"{self.key}_fp_cal"] = self.platt(o[f"{self.key}_fp"])
            if self.platt_nd is not None:
                o["nd_fp_cal"] = self.platt_nd(o["nd_fp"])
        if self.geometry is not None:
            self.geometry.calibrate(outs)
        return outs

    def full(self, o: dict) -> np.ndarray:
        return cf_choice(o, (self.fusion.setting, self.tau.setting), o[f"{self.key}_fp_cal"], self.key)

    def as_dict(self) -> dict:
        out = {
            "fusion": {
                "chosen": list(self.fusion.setting),
                "grid": [[list(s), v] for s, v in self.fusion.grid],
            },
            "tau": {"chosen": self.tau.setting, "grid": self.tau.grid},
            "platt": self.platt.as_dict(),
        }
        if self.platt_nd is not None:
            out["tau nc+dac"] = {"chosen": self.tau_nd.setting, "grid": self.tau_nd.grid}
            out["platt nc+dac"] = self.platt_nd.as_dict()
        if self.geometry is not None:
            out.update({f"geometry {k}": v for k, v in self.geometry.as_dict().items()})
        return out


def choose(val: list[dict], pv: list[dict], key: str = "cf") -> Choices:
    """Every choice on the validation items ``val`` and their predictions ``pv`` for the
    cross-fit recipe ``key`` (for ``"cf"``, also its NC + DAC gate and the recipe with the
    geometry, ``"geo"``)."""
    from trajmem_models.calibration import PlattScaling, expected_calibration_error
    from trajmem_models.protocol import choose_on_validation

    fail_v = failed(val, "dac")
    raw_v = np.concatenate([o[f"{key}_fp"].ravel() for o in pv])
    platt = PlattScaling.fit(raw_v, fail_v)
    grid = [
        (w, lam, t) for w in WEIGHTS for lam in LAMBDAS for t in (TEMPERATURES if lam else TEMPERATURES[:1])
    ]
    fusion = choose_on_validation(
        grid, lambda st: mean_pdms(val, pv, lambda o: cf_choice(o, (st, 1.0), key=key))
    )
    ece = {"raw": expected_calibration_error(raw_v, fail_v),
           "platt (validation)": expected_calibration_error(platt(raw_v), fail_v)}  # fmt: skip
    c = Choices(platt, None, fusion, None, None, ece, {}, key=key)
    if key == "cf":
        fail_nd = failed(val, "nc+dac")
        raw_nd = np.concatenate([o["nd_fp"].ravel() for o in pv])
        c.platt_nd = PlattScaling.fit(raw_nd, fail_nd)
        paper_v = np.concatenate([o["paper_fp"].ravel() for o in pv])
        c.ece = {
            "paper gate (positive weight 8), validation": expected_calibration_error(paper_v, fail_v),
            **ece,
            "nc+dac raw": expected_calibration_error(raw_nd, fail_nd),
            "nc+dac platt (validation)": expected_calibration_error(c.platt_nd(raw_nd), fail_nd),
        }
        c.reliability = {"paper gate": (paper_v, fail_v), "cross-fit gate, Platt": (platt(raw_v), fail_v)}
        c.geometry = choose(val, pv, "geo") if "geo_fp" in pv[0] else None
        if c.geometry is not None:
            c.ece.update({f"geometry gate {k}": v for k, v in c.geometry.ece.items()})
    c.calibrate(pv)
    fp = f"{key}_fp_cal"
    c.tau = choose_on_validation(
        TAUS, lambda t: mean_pdms(val, pv, lambda o: cf_choice(o, (fusion.setting, t), o[fp], key))
    )
    if key == "cf":
        c.tau_nd = choose_on_validation(
            TAUS, lambda t: mean_pdms(val, pv, lambda o: cf_choice(o, (fusion.setting, t), o["nd_fp_cal"]))
        )
    return c


# -- test, once -------------------------------------------------------------------------------
def scene_of(items: list[dict]) -> np.ndarray:
    """The scene name of every scene time of ``items``, in order."""
    return np.concatenate([[p["scene"].name] * len(p["times"]) for p in items])


def balanced(scene_list: list, n: int | None) -> list:
    """The first ``ceil(n / environments)`` scenes of every environment (names ``<env>-...``)
    of ``scene_list``, in its order; all of them when ``n`` is None."""
    if n is None:
        return scene_list
    envs = {sc.name.split("-")[0] for sc in scene_list}
    per, seen = -(-n // max(len(envs), 1)), dict.fromkeys(envs, 0)
    out = []
    for sc in scene_list:
        env = sc.name.split("-")[0]
        if seen[env] < per:
            out.append(sc)
            seen[env] += 1
    return out


class Rows:
    """Per row name, the metrics ``(scene times,)`` of the candidates a rule picks."""

    def __init__(self, test: list[dict]) -> None:
        self.test = test
        self.per_row: dict[str, dict[str, np.ndarray]] = {}
        self.scene_of = scene_of(test)
        self.scenes: dict[str, np.ndarray] = {}  # per row, the scene of each scene time

    def scenes_of(self, name: str) -> np.ndarray:
        """The scene of each of row ``name``'s scene times (the whole test set by default)."""
        return self.scenes.get(name, self.scene_of)

    def aligned(self, name: str, like: str) -> dict[str, np.ndarray]:
        """Row ``name``'s metrics at the scene times of row ``like`` (a row on a share of the
        test scenes: every scene of it is a test scene, its times the same), in ``like``'s
        order, for a paired difference."""
        src, dst = self.scenes_of(name), self.scenes_of(like)
        order = list(dict.fromkeys(dst.tolist()))
        idx = [np.flatnonzero(src == sc) for sc in order]
        if any(len(i) != int((dst == sc).sum()) for i, sc in zip(idx, order)):
            raise ValueError(f"rows {name!r} and {like!r} hold other times of a scene")
        at = np.concatenate(idx) if idx else np.zeros(0, int)
        return {f: v[at] for f, v in self.per_row[name].items()}

    def record(self, name: str, outs: list, choose: Any, items: list[dict] | None = None) -> None:
        """The metrics of the candidates ``choose`` picks from each of ``outs`` (of ``items``,
        by default the intent predictor's test sets)."""
        idx = [choose(o) for o in outs]
        if items is not None:
            self.scenes[name] = scene_of(items)
        self.per_row[name] = {
            f: np.concatenate([p["labels"][f][np.arange(len(i)), i] for p, i in zip(items or self.test, idx)])
            for f in SUB
        }


def test_rows(pools: Pools, test: list[dict], ks: tuple[int, ...], m: Models, c: Choices,
              producers: dict[str, Any], scene_list: list, stride: int) -> Rows:  # fmt: skip
    """Every test row, scored once: intent@1, per K the oracle-best and both recipes' full
    planners (scored on sets of that size), the ablations at the headline K, the logged driver,
    and other queries (``producers``) into the cross-fit selection, at every ``stride``-th time
    of ``scene_list`` (all or a share of the test scenes: their rows carry their own scenes).
    Adds the test ECE to ``c.ece``."""
    from trajmem_models.calibration import expected_calibration_error

    big = ks[-1]
    rows = Rows(test)

    def paper_full(o: dict) -> np.ndarray:
        return trajmem.select(
            o["res"], scores=o["paper_s"], failure_probability=o["paper_fp"], tau=PAPER_TAU
        ).index

    def paper_gate(o: dict) -> np.ndarray:
        return trajmem.select(o["res"], failure_probability=o["paper_fp"], tau=PAPER_TAU).index

    def gate_only(ch: Choices) -> Any:
        def pick(o: dict) -> np.ndarray:
            fp, tau = o[f"{ch.key}_fp_cal"], ch.tau.setting
            return trajmem.select(o["res"], failure_probability=fp, tau=tau, fallback="least_risk").index

        return pick

    def scorer_only(ch: Choices) -> Any:
        return lambda o: cf_choice(o, (ch.fusion.setting, 1.0), key=ch.key)

    g = c.geometry

    rows.record("intent, K=1", [np.zeros(len(p["times"]), int) for p in test], lambda z: z)
    for kk in ks:
        po = c.calibrate(predictions(test, kk, m))
        rows.record(
            f"oracle-best, K={kk}", [p["labels"]["pdms"][:, :kk] for p in test], lambda lab: lab.argmax(1)
        )
        rows.record(f"paper: full planner, K={kk}", po, paper_full)
        rows.record(f"cross-fit: full planner, K={kk}", po, c.full)
        if g is not None:
            rows.record(f"{GEO}: full planner, K={kk}", po, g.full)
        if kk != big:
            continue
        rows.record(f"cross-fit: full planner, NC+DAC gate, K={kk}", po,
                    lambda o: cf_choice(o, (c.fusion.setting, c.tau_nd.setting), o["nd_fp_cal"]))  # fmt: skip
        rows.record("paper: scorer, no gate", po, lambda o: o["paper_s"].argmax(1))
        rows.record("paper: gate, no scorer", po, paper_gate)
        rows.record("cross-fit: scorer, no gate", po, scorer_only(c))
        rows.record("cross-fit: gate, no scorer", po, gate_only(c))
        cal_t = np.concatenate([o["cf_fp_cal"].ravel() for o in po])
        c.ece["platt, test"] = expected_calibration_error(cal_t, failed(test, "dac"))
        if g is not None:
            rows.record(f"{GEO}: scorer, no gate", po, scorer_only(g))
            rows.record(f"{GEO}: gate, no scorer", po, gate_only(g))
            cal_g = np.concatenate([o["geo_fp_cal"].ravel() for o in po])
            c.ece["geometry gate platt, test"] = expected_calibration_error(cal_g, failed(test, "dac"))
    rows.per_row["logged driver"] = {f: np.concatenate([p["human"][f] for p in test]) for f in SUB}
    for qname, producer in producers.items():  # what intent adds, apart from what selection adds
        other = pools.of_producer(producer, scene_list, stride)
        oo = c.calibrate(predictions(other, big, m))
        rows.record(f"{qname}, K=1", [np.zeros(len(p["times"]), int) for p in other], lambda z: z, other)
        rows.record(f"{qname} + cross-fit scorer + gate, K={big}", oo, c.full, other)
        if g is not None:
            rows.record(f"{qname} + {GEO} scorer + gate, K={big}", oo, g.full, other)
    return rows


def table(rows: Rows) -> list[dict]:
    """One line per row: PDMS with its 95 % interval over scenes and every sub-score (%)."""
    from trajmem_models.protocol import bootstrap_interval

    out = []
    for name, v in rows.per_row.items():
        iv = bootstrap_interval(100 * v["pdms"], rows.scenes_of(name))
        out.append({"row": name, "PDMS": iv.mean, "95% CI": f"{iv.lo:.1f}-{iv.hi:.1f}",
                    **{f.upper(): 100 * float(np.mean(v[f])) for f in SUB if f != "pdms"}})  # fmt: skip
    return out


def differences(rows: Rows, ks: tuple[int, ...], queries: tuple[str, ...]) -> dict[str, Any]:
    """The paired differences (PDMS points; DAC for the gate) and the share of the gap to the
    oracle each recipe closes, at the headline K ``ks[-1]``."""
    from trajmem_models.protocol import paired_difference

    K, s, per_row = ks[-1], rows.scene_of, rows.per_row
    pd = {n: 100 * v["pdms"] for n, v in per_row.items()}
    diffs: dict[str, Any] = {}
    for recipe in ("paper", "cross-fit", GEO):
        if f"{recipe}: full planner, K={K}" not in pd:
            continue
        full = pd[f"{recipe}: full planner, K={K}"]
        diffs[f"{recipe}: full - intent@1"] = paired_difference(full, pd["intent, K=1"], s)
        diffs[f"{recipe}: full - scorer, no gate"] = paired_difference(
            full, pd[f"{recipe}: scorer, no gate"], s
        )
        diffs[f"{recipe}: full - gate, no scorer"] = paired_difference(
            full, pd[f"{recipe}: gate, no scorer"], s
        )
        full_dac, nogate_dac = (100 * per_row[n]["dac"] for n in (f"{recipe}: full planner, K={K}",
                                                                   f"{recipe}: scorer, no gate"))  # fmt: skip
        diffs[f"{recipe}: DAC, full - scorer, no gate"] = paired_difference(full_dac, nogate_dac, s)
        if 50 in ks and K != 50:
            diffs[f"{recipe}: K={K} - K=50"] = paired_difference(full, pd[f"{recipe}: full planner, K=50"], s)
        oracle = pd[f"oracle-best, K={K}"].mean() - pd["intent, K=1"].mean()
        diffs[f"{recipe}: gap to oracle closed"] = (full.mean() - pd["intent, K=1"].mean()) / max(
            oracle, 1e-9
        )
    diffs["cross-fit: NC+DAC gate - DAC gate"] = paired_difference(
        pd[f"cross-fit: full planner, NC+DAC gate, K={K}"], pd[f"cross-fit: full planner, K={K}"], s
    )
    for q in queries:  # on the producers' own scenes (``--producer-scenes``)
        diffs[f"intent@1 - {q}, K=1"] = paired_difference(
            rows.aligned("intent, K=1", f"{q}, K=1")["pdms"] * 100,
            pd[f"{q}, K=1"],
            rows.scenes_of(f"{q}, K=1"),
        )
        diffs[f"{q} + selection - {q}, K=1"] = paired_difference(
            pd[f"{q} + cross-fit scorer + gate, K={K}"], pd[f"{q}, K=1"], rows.scenes_of(f"{q}, K=1")
        )
    if f"{GEO}: full planner, K={K}" in pd:
        diffs[f"{GEO} - cross-fit, full planner"] = paired_difference(
            pd[f"{GEO}: full planner, K={K}"], pd[f"cross-fit: full planner, K={K}"], s
        )
        for q in queries:
            diffs[f"{q} + {GEO} selection - {q}, K=1"] = paired_difference(
                pd[f"{q} + {GEO} scorer + gate, K={K}"], pd[f"{q}, K=1"], rows.scenes_of(f"{q}, K=1")
            )
    return diffs


def difference_table(diffs: dict[str, Any]) -> list[dict]:
    return [
        {"difference (paired, PDMS points)": n, "mean": d if isinstance(d, float) else d.mean,
         "95% CI": "" if isinstance(d, float) else f"{d.lo:+.2f} to {d.hi:+.2f}"}
        for n, d in diffs.items()
    ]  # fmt: skip


# -- plots ------------------------------------------------------------------------------------
def plot_k_curve(ks: tuple[int, ...], rows: Rows, path: Path) -> Path | None:
    """PDMS against K of both recipes, the oracle-best and intent@1 (None without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    pd = {n: 100 * v["pdms"] for n, v in rows.per_row.items()}
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, style in (
        ("paper: full planner", "o-"),
        ("cross-fit: full planner", "s-"),
        (f"{GEO}: full planner", "^-"),
        ("oracle-best", "k--"),
    ):
        if f"{name}, K={ks[-1]}" not in pd:
            continue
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


def plot_reliability(reliability: dict, path: Path) -> Path | None:
    """The gates' reliability diagram on validation (None without matplotlib)."""
    try:
        from trajmem_models.calibration import plot_reliability as plot
    except ImportError:  # no matplotlib (the plots extra)
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        plot(reliability, path)
    except ImportError:
        return None
    return path


class Timer:
    """Seconds per named stage (``with timer("intent"): ...``) and in all."""

    def __init__(self) -> None:
        self.t0, self.seconds = time.perf_counter(), {}

    def __call__(self, name: str) -> Any:
        timer = self

        class _Span:
            def __enter__(self) -> None:
                self.t = time.perf_counter()

            def __exit__(self, *exc: object) -> None:
                timer.seconds[name] = timer.seconds.get(name, 0.0) + time.perf_counter() - self.t

        return _Span()

    def total(self) -> dict[str, float]:
        return {**self.seconds, "total": time.perf_counter() - self.t0}


# -- the chosen planner: saved, and driving ---------------------------------------------------
def recipe_parts(m: Models, c: Choices, geometry: bool) -> tuple[Any, Any, float]:
    """``(fused scorer, calibrated gate, τ)`` of the cross-fit recipe (``geometry``: the one
    whose scorer reads the candidates' geometry) as validation chose them."""
    from trajmem_models.scorer.fused import CalibratedGate, FusedScorer

    ch = c.geometry if geometry else c
    scorer, gate = (m.scorer_geo, m.gate_geo) if geometry else (m.scorer_cf, m.gate_cf)
    w, lam, temp = ch.fusion.setting
    return FusedScorer(scorer, w, lam, temp), CalibratedGate(gate, ch.platt), float(ch.tau.setting)


def save_planner(directory: Path, pred: Any, vec: Any, m: Models, c: Choices) -> Path:
    """The final intent predictor, its scene encoder and both cross-fit recipes' selections
    (:func:`trajmem_models.scorer.fused.save_selection`) under ``directory``."""
    from trajmem_models.scorer.fused import save_selection

    pred.save(directory / "intent")
    vec.save(directory / "vector-encoder")
    save_selection(directory / "selection-cross-fit", *recipe_parts(m, c, False))
    if c.geometry is not None:
        save_selection(directory / "selection-geometry", *recipe_parts(m, c, True))
    return directory


def drivers(pred: Any, vec: Any, mem: Any, enc: Any, k: int, m: Models, c: Choices) -> dict[str, Any]:
    """The closed-loop drivers of a selection run (:func:`planner_drivers`) with the recipe
    with geometry where validation chose one, else the cross-fit recipe."""
    geo = c.geometry is not None
    return planner_drivers(pred, vec, mem, enc, k, recipe_parts(m, c, geo), GEO if geo else "cross-fit")


def planner_drivers(
    pred: Any, vec: Any, mem: Any, enc: Any, k: int, selection: tuple[Any, Any, float], name: str
) -> dict[str, Any]:
    """Constant-velocity retrieval and the intent predictor at K = 1, the full planner of
    ``selection = (fused scorer, calibrated gate, τ)`` at ``k`` (the least-risk fallback) and,
    beyond the paper, that planner behind the safety filter with the brake fallback (every
    candidate colliding: the least-risk path, braked until it touches nothing)."""
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.safety import SafetyFilter
    from trajmem_models.sim.closed_loop import RetrievalDriver, SceneRetrievalDriver

    scorer, gate, tau = selection
    cv = trajmem.ConstantVelocityProducer(enc)  # the memory's encoder
    plain = {"exclude_column": None}
    return {
        "constant-velocity retrieval, K=1": RetrievalDriver(RetrievalPlanner(cv, mem, k=1, **plain)),
        "intent, K=1": SceneRetrievalDriver(RetrievalPlanner(pred, mem, k=1, **plain), vec),
        f"{name}: full planner, K={k}": SceneRetrievalDriver(
            RetrievalPlanner(
                pred, mem, k=k, scorer=scorer, gate=gate, tau=tau, fallback="least_risk", **plain
            ),
            vec,
        ),
        f"{name}: full planner + safety filter, brake fallback, K={k}": SceneRetrievalDriver(
            RetrievalPlanner(
                pred, mem, k=k, scorer=scorer, gate=SafetyFilter(gate), tau=tau, fallback="brake", **plain
            ),
            vec,
            safety=True,
        ),  # fmt: skip
    }
