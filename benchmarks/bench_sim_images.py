"""The image path on simulated scenes: top-down frames of highway-env scenes through a V-JEPA 2
backbone into the intent predictor, against the same predictor without images.

    python benchmarks/bench_sim_images.py                         # 200 train / 40 test scenes
    python benchmarks/bench_sim_images.py --train 40 --test 8     # a quick look

Scenes: ``trajmem_models.sim`` (highway, merge, roundabout, intersection; the split by seed of
``split_of``), cached in ``$TRAJMEM_CACHE/sim``. Samples: every ``--stride``-th eligible time,
4 top-down frames each (t−1.5 … t, each in its own ego frame, ``trajmem_models.topdown``,
``--size`` px, 64 m across). Backbone: a randomly initialised ``VJEPA2Model`` (hidden 256, 4
blocks, 4 heads, 128² crops, 128 tokens for 4 frames) — no real weights are reachable here, so
the backbone's features are random projections of the frames; the paper's frozen V-JEPA 2
would see more. Its tokens are cached (float16, the clean view) in ``$TRAJMEM_CACHE/features``.
Memory: the training scenes' ego futures (every eligible time), Fourier keys. Intent
predictor (width 64, 2 blocks): history + command only, and history + command + the frames'
tokens, same recipe and seed. Held out: validation cosine, minADE@1 of the K = 1 retrieval and
its PDMS (built-in evaluator), with 95 % bootstrap intervals over scenes; constant velocity
and the logged driver as references. Writes ``benchmarks/results/bench_sim_images.json`` and a
strip of one sample's frames (``sim_images_frames.png``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402

SUB = ("nc", "dac", "ttc", "c", "ep", "pdms")


def bootstrap(values: np.ndarray, groups: np.ndarray, n: int = 1000) -> tuple[float, float]:
    """95 % interval of the mean, resampling whole groups (scenes)."""
    rng = np.random.default_rng(42)
    names = np.unique(groups)
    sums = np.array([values[groups == g].sum() for g in names])
    counts = np.array([(groups == g).sum() for g in names])
    pick = rng.integers(0, len(names), (n, len(names)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def make_scenes(n_train: int, n_test: int, duration: float) -> tuple[list, list]:
    """Training and held-out scenes (the split by seed of ``split_of``), cached."""
    from trajmem_models.labels import load_scene
    from trajmem_models.sim import ENVS, generate_scenes, split_seeds

    envs = sorted(ENVS)
    seeds = split_seeds(n_train, n_test, envs)
    split = {
        w: [
            load_scene(generate_scenes(env, 1, seed=s, duration_s=duration, progress=False)[0])
            for env in envs
            for s in seeds[(env, w)]
        ]
        for w in ("train", "test")
    }
    return split["train"], split["test"]


def random_backbone():
    """A randomly initialised small ``VJEPA2Model`` (no weights are reachable here)."""
    from transformers import VJEPA2Config

    from trajmem_models.backbones import VJEPA2Backbone

    cfg = VJEPA2Config(
        hidden_size=256,
        num_hidden_layers=4,
        num_attention_heads=4,
        crop_size=128,
        frames_per_clip=4,
        pred_hidden_size=64,
        pred_num_hidden_layers=1,
        pred_num_attention_heads=4,
    )
    return VJEPA2Backbone.from_config(cfg, name="vjepa2-small-128-random")


def feature_cache(bb, ids: list[str], frames: np.ndarray, tag: str, views: int):
    """The backbone's tokens of every sample's frames (clean + ``views`` augmented), cached in
    ``$TRAJMEM_CACHE/features``; returns ``(cache, path)``."""
    from trajmem.cache import cache_dir
    from trajmem_models.backbones import preprocess_frames
    from trajmem_models.feature_cache import AugmentConfig, FeatureCache, build_feature_cache

    path = cache_dir("features") / f"sim-bev-{tag}-{bb.fingerprint[7:19]}.h5"
    if not path.exists():

        def pixels(i):
            return preprocess_frames(frames[i : i + 1], crop_size=bb.crop_size, mode="resize")[0]

        build_feature_cache(path, bb, ids, pixels, augment=AugmentConfig(n_augmented=views), progress=True)
    return FeatureCache(path, backbone_fingerprint=bb.fingerprint), path


def train_predictors(samples, tr_idx, te_idx, enc, cache, token_dim: int, epochs: int, timing: dict):
    """The intent predictor without and with the frames' tokens, same recipe and seed:
    ``({name: predictor}, {name: training summary})``."""
    from trajmem_models.intent import IntentConfig
    from trajmem_models.training import IntentTrainConfig, train_intent

    itc = IntentTrainConfig(lr=1e-3, epochs=epochs, batch_size=32, keep="best", amp="off")
    preds, infos = {}, {}
    for use_images in (False, True):
        name = "intent (history + command + frames)" if use_images else "intent (history + command)"
        icfg = IntentConfig.small(
            scene_dim=token_dim, latent_dim=enc.latent_dim, use_images=use_images, width=64, depth=2, heads=4
        )
        t0 = time.perf_counter()
        r = train_intent(
            samples,
            tr_idx,
            te_idx,
            trajectory_encoder=enc,
            cache=cache,
            config=icfg,
            train_config=itc,
            progress=True,
        )
        timing[name] = time.perf_counter() - t0
        preds[name], infos[name] = r.predictor, r.summary()
        print(f"{name}: val cos {r.initial_val_cos:.3f} -> {r.best_val_cos:.3f}", flush=True)
    return preds, infos


def held_out_rows(test: list, s_te, mem, enc, preds: dict, infos: dict, tokens: np.ndarray) -> list[dict]:
    """Per query (constant velocity, each predictor, the logged driver): the K = 1 retrieval's
    PDMS with a 95 % interval over scenes, sub-scores, minADE@1, validation cosine."""
    from trajmem_models.intent import IntentBatch
    from trajmem_models.labels import PDMEvaluator

    class Held:
        history, future, speed, command = s_te.history, s_te.future, s_te.speed, s_te.command

    def intent_batch(p):
        return IntentBatch(
            history=s_te.history, command=s_te.command, scene=tokens if p.config.use_images else None
        )

    queries = {
        "constant velocity, K=1": trajmem.ConstantVelocityProducer(enc).produce(Held),
        **{f"{n}, K=1": p.produce(intent_batch(p)) for n, p in preds.items()},
    }
    by_name = {sc.name: sc for sc in test}
    where = [(i.rsplit("_t", 1)[0], int(i.rsplit("_t", 1)[1])) for i in s_te.ids]
    ev = PDMEvaluator(test)
    chosen = {n: mem.search(q, 1).trajectories[:, 0] for n, q in queries.items()}
    chosen["logged driver"] = s_te.future
    rows = []
    scene_of = np.array([n for n, _ in where])
    for name, traj in chosen.items():
        labs = [ev.label_one(by_name[n], t, traj[i][None]) for i, (n, t) in enumerate(where)]
        vals = {f: np.array([float(x[f][0]) for x in labs]) for f in SUB}
        ade = np.linalg.norm(traj[..., :2] - s_te.future[..., :2], axis=-1).mean(-1)
        lo, hi = bootstrap(vals["pdms"], scene_of)
        rows.append(
            {
                "row": name,
                "PDMS": 100 * vals["pdms"].mean(),
                "95% CI": f"{100 * lo:.1f}-{100 * hi:.1f}",
                **{f.upper(): 100 * vals[f].mean() for f in SUB[:-1]},
                "minADE@1": float(ade.mean()),
                "val_cos": infos.get(name.removesuffix(", K=1"), {}).get("best_val_cos"),
            }
        )
    return rows


def plot_strip(s_te, path):
    """The 4 frames of one held-out sample (None without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    i = len(s_te.ids) // 2
    fig, axes = plt.subplots(1, 4, figsize=(8, 2.3))
    for j, axi in enumerate(axes):
        axi.imshow(s_te.frames[i, j])
        axi.set_axis_off()
        axi.set_title(f"t {(-15 + 5 * j) / 10:+.1f} s", fontsize=8)
    fig.suptitle(f"{s_te.ids[i]}: the 4 frames of one held-out sample", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem_models.topdown import TopDownConfig, camera_samples
    from trajmem_models.training import IntentSamples

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=200, help="training scenes in all (split over the envs)")
    ap.add_argument("--test", type=int, default=40, help="held-out scenes in all")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--stride", type=int, default=5, help="a sample every STRIDE-th eligible time")
    ap.add_argument("--size", type=int, default=128, help="pixels per side of a frame")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--views", type=int, default=2, help="augmented views per sample (the paper's erasing)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.manual_seed(42)
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    train, test = make_scenes(a.train, a.test, a.duration)
    timing["scenes"] = time.perf_counter() - t_start
    t0 = time.perf_counter()
    view = TopDownConfig(size=a.size)
    s_tr, _, _ = camera_samples(train, stride=a.stride, cfg=view)
    s_te, _, _ = camera_samples(test, stride=a.stride, cfg=view)
    timing["render"] = time.perf_counter() - t0
    print(
        f"{len(s_tr.ids)} training and {len(s_te.ids)} held-out samples of {len(train)} + {len(test)} scenes"
    )
    bb = random_backbone()
    ids = s_tr.ids + s_te.ids
    t0 = time.perf_counter()
    tag = f"{a.size}-{a.stride}-{a.views}-{a.train}x{a.test}-{a.duration:g}"
    cache, path = feature_cache(bb, ids, np.concatenate([s_tr.frames, s_te.frames]), tag, a.views)
    timing["features"] = time.perf_counter() - t0
    enc = trajmem.encoders.FourierEncoder()
    mem_fut = np.concatenate([np.stack([sc.window(int(t))[1] for t in sc.eligible_times()]) for sc in train])
    mem = trajmem.TrajectoryMemory.build(mem_fut, enc, progress=False)
    samples = IntentSamples(
        ids=ids,
        history=np.concatenate([s_tr.history, s_te.history]),
        command=np.concatenate([s_tr.command, s_te.command]),
        future=np.concatenate([s_tr.future, s_te.future]),
    )
    tr_idx, te_idx = np.arange(len(s_tr.ids)), np.arange(len(s_tr.ids), len(ids))
    preds, infos = train_predictors(samples, tr_idx, te_idx, enc, cache, bb.token_dim, a.epochs, timing)
    tokens = cache.get(cache.rows(s_te.ids), np.zeros(len(s_te.ids), np.int64))[0]
    t0 = time.perf_counter()
    rows = held_out_rows(test, s_te, mem, enc, preds, infos, tokens)
    timing["evaluation"] = time.perf_counter() - t0
    print_table(rows, ["row", "PDMS", "95% CI", "NC", "DAC", "TTC", "C", "EP", "minADE@1", "val_cos"])
    strip = plot_strip(s_te, RESULTS / "sim_images_frames.png")
    payload = {
        "rows": rows,
        "samples": {"train": len(s_tr.ids), "test": len(s_te.ids)},
        "scenes": {"train": len(train), "test": len(test)},
        "memory": len(mem),
        "backbone": bb.identity,
        "feature_cache": str(path),
        "intent": infos,
        "timing_s": timing,
        "strip": None if strip is None else str(strip),
        "seconds": time.perf_counter() - t_start,
        "args": vars(a),
    }
    write_json("bench_sim_images", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
