"""The intent predictor on the 62 real KITTI camera samples, end to end on the CPU.

    python benchmarks/bench_intent.py                       # small random V-JEPA 2, ~10 min
    python benchmarks/bench_intent.py --backbone facebook/vjepa2-vitl-fpc64-256   # the real size

Backbone: ``VJEPA2Model`` through transformers; no hub is reachable, so without local weights
it is randomly initialised (the report says so: ``backbone_pretrained``). Trajectory encoder:
the trained small Stage-1 encoder of ``$TRAJMEM_CACHE/encoders/stage1-small`` (regenerate
with ``python benchmarks/bench_stage1.py --epochs 200 --lr 1e-3``). Split by KITTI sequence:
train on 06, validate on 01, and the other way round; every number is pooled over both folds.

Predictor: width 64, 2 blocks, 4 heads (a CPU size), AdamW at ``--lr``, ``--steps`` steps of 16.
Reported: validation cosine to the target latents; minADE@K (K = 1, 10, 50, 300) of retrieval
from a real memory (every window of real_windows.npz except the two KITTI sequences the
samples come from), for the predictor with images, the same predictor without images (history
and command only), the constant-velocity producer and the oracle producer. The command is
derived from the future (y at 4 s), so only the no-image comparison tells what images add.
Writes benchmarks/results/bench_intent.json.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem.cache import cache_dir  # noqa: E402
from trajmem.producers import ConstantVelocityProducer, OracleProducer  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KS = (1, 10, 50, 300)


def main(argv: list[str] | None = None) -> dict:
    import torch

    from trajmem_models.backbones import VJEPA2Backbone, preprocess_frames
    from trajmem_models.feature_cache import FeatureCache, build_feature_cache
    from trajmem_models.intent import IntentBatch, IntentConfig
    from trajmem_models.kitti import load_kitti_frames
    from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument(
        "--backbone", default="small", help="'small' (random, hidden 256) or a V-JEPA 2 name/path"
    )
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--lr", type=float, default=3e-4, help="paper: 1e-5 (for 24 blocks on NAVSIM)")
    ap.add_argument(
        "--amp",
        default="off",
        help="bf16 autocast: 'off' (default: with autocast this "
        "small model took ~2 s per step on this CPU), 'auto' or 'bf16'",
    )
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.manual_seed(42)
    data = Path(a.data)
    s = load_kitti_frames(data / "kitti_frames")
    enc = trajmem.encoders.TrajectoryEncoder.load(cache_dir("encoders", "stage1-small"))
    if a.backbone == "small":
        bb = VJEPA2Backbone.small()
    else:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            bb = VJEPA2Backbone.from_pretrained(a.backbone, random_init=True)  # says so
        for w in caught:
            print(f"WARNING: {w.message}")
    path = cache_dir("features") / f"kitti-{bb.fingerprint[7:23]}.h5"
    if not path.exists():
        px = preprocess_frames(s.frames, crop_size=bb.crop_size)
        build_feature_cache(path, bb, s.ids, lambda i: px[i])
    cache = FeatureCache(path, backbone_fingerprint=bb.fingerprint)

    w = trajmem.data.load_windows(data / "real_windows.npz")
    keep = ~np.isin(w.log_keys, ["kitti/06", "kitti/01"])
    mem = trajmem.TrajectoryMemory.build(w.future[keep], enc, progress=False)
    samples = IntentSamples(ids=s.ids, history=s.history, command=s.command, future=s.future)
    folds = [("06", "01"), ("01", "06")]
    results: dict[str, dict[int, list[float]]] = {}
    cosines: dict[str, list[float]] = {"images": [], "no images": []}
    train_info = {}

    class Scenes:
        pass

    for train_seq, val_seq in folds:
        tr, va = np.where(s.sequence == train_seq)[0], np.where(s.sequence == val_seq)[0]
        sc = Scenes()
        sc.future, sc.history, sc.speed = s.future[va], s.history[va], s.speed[va]
        queries = {
            "oracle": OracleProducer(enc).produce(sc),
            "constant velocity": ConstantVelocityProducer(enc).produce(sc),
        }
        for use_images in (True, False):
            name = "images" if use_images else "no images"
            cfg = IntentConfig.small(
                scene_dim=bb.token_dim, latent_dim=enc.latent_dim, use_images=use_images, width=64, depth=2
            )
            r = train_intent(
                samples,
                tr,
                va,
                trajectory_encoder=enc,
                cache=cache,
                config=cfg,
                train_config=IntentTrainConfig(
                    lr=a.lr, steps=a.steps, batch_size=16, eval_every=25, amp=a.amp
                ),
            )
            cosines[name].append(r.best_val_cos)
            train_info[f"{name} (train {train_seq})"] = r.summary()
            scene = (
                cache.get(cache.rows([s.ids[i] for i in va]), np.zeros(len(va), np.int64))[0]
                if use_images
                else None
            )
            queries[f"intent ({name})"] = r.predictor.produce(
                IntentBatch(history=s.history[va], command=s.command[va], scene=scene)
            )
        for name, q in queries.items():
            res = mem.search(q, max(KS))
            err = trajmem.trajectory.ade(res.trajectories, s.future[va][:, None])
            for k in KS:
                results.setdefault(name, {}).setdefault(k, []).extend(err[:, :k].min(1).tolist())
    rows = []
    for name, per_k in results.items():
        row = {"producer": name, **{f"minADE@{k}": float(np.mean(v)) for k, v in per_k.items()}}
        key = name.removeprefix("intent (").removesuffix(")")
        if key in cosines:
            row["val_cos"] = float(np.mean(cosines[key]))
        rows.append(row)
    print(
        f"\n{len(s.ids)} KITTI samples, 2 folds by sequence; memory {len(mem):,} real windows "
        "(no KITTI 06/01); "
        f"backbone {bb.name} (pretrained: {bb.pretrained})"
    )
    table = print_table(rows, ["producer", "val_cos", *[f"minADE@{k}" for k in KS]])
    payload = {
        "backbone": bb.identity,
        "backbone_pretrained": bb.pretrained,
        "rows": rows,
        "training": train_info,
        "table": table,
        "memory": len(mem),
        "trajectory_encoder": enc.fingerprint,
    }
    write_json("bench_intent", payload, a.out)
    return payload


if __name__ == "__main__":
    main()
