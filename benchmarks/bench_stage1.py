"""The Stage-1 trajectory encoder on real data: reconstruction on held-out logs, training time,
and neighbour agreement against the Fourier encoder and a randomly initialised encoder.

    python benchmarks/bench_stage1.py                      # small variant, trained (or cached)
    python benchmarks/bench_stage1.py --paper-seconds 600  # + the paper-size encoder, briefly
    python benchmarks/bench_stage1.py --epochs 200 --lr 1e-3 --batch-size 128 --amp off \
        --name stage1-small-b128                           # another recipe, its own checkpoint
    python benchmarks/bench_stage1.py --epochs 160 --lr 1e-3 --batch-size 128 --amp off \
        --dropout 0 --name stage1-small-d0                 # the same without dropout

Training data: the training logs of ../shared/data/real_windows.npz (split by log, seed 42),
the nuPlan vocabulary, and the mirror images (y, heading -> -y, -heading) of both. Validation:
the held-out logs. The checkpoint goes to $TRAJMEM_CACHE/encoders/stage1-small (reused when
its training recipe matches; --retrain forces a new one). Writes benchmarks/results/bench_stage1.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem.cache import cache_dir  # noqa: E402
from trajmem.encoders import (  # noqa: E402
    FourierEncoder,
    TrainConfig,
    TrajectoryEncoder,
    TrajectoryEncoderConfig,
    train_autoencoder,
)
from trajmem.encoders.training import evaluate  # noqa: E402
from trajmem.stats import neighbour_agreement  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def training_set(w, train_idx, vocab):
    base = np.concatenate([w.future[train_idx], vocab.astype(np.float32)])
    mirror = base.copy()
    mirror[..., 1:] *= -1
    return np.concatenate([base, mirror])


def per_source(enc, val):
    out = {}
    for src in sorted(set(val.source)):
        sel = val.source == src
        n_logs = len(set(val.log_keys[sel]))
        out[src] = {**evaluate(enc, val.future[sel]), "windows": int(sel.sum()), "logs": n_logs}
    out["pooled"] = {**evaluate(enc, val.future), "windows": len(val), "logs": len(set(val.log_keys))}
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--amp", choices=("auto", "bf16", "off"), default="auto")
    ap.add_argument("--dropout", type=float, default=None, help="the small variant's (default 0.1)")
    ap.add_argument("--name", default="stage1-small", help="checkpoint directory in the cache")
    ap.add_argument("--retrain", action="store_true")
    ap.add_argument("--paper-seconds", type=float, default=0.0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    w = trajmem.data.load_windows(Path(args.data) / "real_windows.npz")
    vocab = np.load(Path(args.data) / "vocab_nuplan_8192.npy", allow_pickle=False)
    tr, te = trajmem.data.split_by_log(w.log_keys, groups=w.source, seed=42)
    train = training_set(w, tr, vocab)
    val = w.subset(te)
    cfg = TrajectoryEncoderConfig.small(**({} if args.dropout is None else {"dropout": args.dropout}))
    tc = TrainConfig(epochs=args.epochs, lr=args.lr, amp=args.amp, batch_size=args.batch_size)
    ckpt = cache_dir("encoders", args.name)
    recipe_keys = ("epochs", "lr", "batch_size", "seed")
    recipe = {
        "config": cfg.to_json(),
        # amp joins the recipe only when chosen, so checkpoints of the default recipe stay valid
        "train": {k: getattr(tc, k) for k in recipe_keys + (("amp",) if tc.amp != "auto" else ())},
        "n_train": len(train),
    }
    meta = ckpt / "config.json"
    trained = None
    if not args.retrain and meta.exists():
        saved = json.loads(meta.read_text()).get("training", {})
        if saved.get("recipe") == recipe:
            trained = TrajectoryEncoder.load(ckpt)
            train_info = saved
    if trained is None:
        r = train_autoencoder(train, val.future, config=cfg, train_config=tc, progress=True)
        trained = r.encoder
        train_info = {**r.summary(), "recipe": recipe}
        trained.save(ckpt, extra={"training": train_info})
    shown = ("seconds", "steps", "best_epoch", "best_val_ade", "untrained_val_ade", "amp")
    results = {
        "small": {
            "training": {k: train_info[k] for k in shown},
            "reconstruction": per_source(trained, val),
            "checkpoint": str(ckpt),
        }
    }
    if args.paper_seconds > 0:
        rp = train_autoencoder(
            train,
            val.future,
            config=TrajectoryEncoderConfig(),
            train_config=TrainConfig(epochs=1000, lr=2e-4, max_seconds=args.paper_seconds),
            progress=True,
        )
        results["paper"] = {
            "training": {
                k: getattr(rp, k) for k in ("seconds", "steps", "best_val_ade", "untrained_val_ade", "amp")
            },
            "reconstruction": per_source(rp.encoder, val),
        }
    # neighbour agreement: memory = training windows (real), queries = held-out windows
    agreement = {}
    q_idx = np.arange(0, len(val), 2)
    for name, enc in (
        ("trained small", trained),
        ("Fourier", FourierEncoder()),
        ("random-init small", TrajectoryEncoder(cfg, seed=7)),
    ):
        mem = trajmem.TrajectoryMemory.build(w.future[tr], enc, progress=False)
        q = trajmem.Query(enc.encode(val.future[q_idx]), enc.fingerprint)
        agreement[name] = neighbour_agreement(mem, q, val.future[q_idx])
    results["neighbour_agreement"] = agreement

    rows = []
    for size in [s for s in ("small", "paper") if s in results]:
        for src, ev in results[size]["reconstruction"].items():
            rows.append(
                {
                    "encoder": size,
                    "source": src,
                    "logs": ev["logs"],
                    "windows": ev["windows"],
                    "ADE_m": ev["ade"],
                    "FDE_m": ev["fde"],
                }
            )
    print("\nReconstruction on held-out logs")
    t1 = print_table(rows, ["encoder", "source", "logs", "windows", "ADE_m", "FDE_m"])
    print("\nTraining")
    t2 = print_table(
        [{"encoder": s, **results[s]["training"]} for s in ("small", "paper") if s in results],
        ["encoder", "seconds", "steps", "best_val_ade", "untrained_val_ade", "amp"],
    )
    print(f"\nNeighbour agreement ({len(q_idx)} held-out queries, memory of {len(tr):,} training windows)")
    t3 = print_table(
        [{"encoder": k, **v} for k, v in agreement.items()],
        ["encoder", "agreement", "ade_cosine_top1", "ade_min", "excess_ade"],
    )
    payload = {"results": results, "tables": [t1, t2, t3]}
    write_json("bench_stage1", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
