"""``trajmem train-encoder``: the Stage-1 trajectory autoencoder (needs torch)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def cmd_train_encoder(args: Any) -> int:
    from ..cache import cache_dir
    from ..data import split_by_log
    from ..encoders.training import TrainConfig, evaluate, train_autoencoder
    from ..encoders.transformer import TrajectoryEncoderConfig
    from .common import read_data, to_json

    w = read_data(args)
    train_idx, val_idx = split_by_log(w.log_keys, groups=w.source, seed=args.seed)
    train = w.future[train_idx]
    if args.vocab:
        vocab = np.load(args.vocab, allow_pickle=False)
        train = np.concatenate([train, vocab.astype(np.float32)])
    if args.mirror:  # mirror images: y and heading negated
        mirror = train.copy()
        mirror[..., 1:] *= -1
        train = np.concatenate([train, mirror])
    sizes = {} if args.dropout is None else {"dropout": args.dropout}
    cfg = TrajectoryEncoderConfig.small(**sizes) if args.size == "small" else TrajectoryEncoderConfig(**sizes)
    recipe = {"lr": args.lr, "batch_size": args.batch_size}
    tc = TrainConfig(
        **{k: v for k, v in recipe.items() if v is not None},
        epochs=args.epochs,
        amp=args.amp,
        max_steps=args.max_steps,
        max_seconds=args.max_seconds,
        seed=args.seed,
    )
    out = Path(args.out) if args.out else cache_dir("encoders", f"stage1-{args.size}", create=False)
    r = train_autoencoder(
        train,
        w.future[val_idx],
        config=cfg,
        train_config=tc,
        device=args.device,
        checkpoint_dir=out,
        resume=args.resume or args.resume_with_changes,
        resume_with_changes=args.resume_with_changes,
        progress=not args.quiet,
    )
    val = w.subset(val_idx)
    per_source = {}
    for src in sorted(set(val.source)):
        sel = val.source == src
        per_source[src] = evaluate(r.encoder, val.future[sel])
    report = {
        **r.summary(),
        "checkpoint": r.checkpoint,
        "val_per_source": per_source,
        "val_pooled": evaluate(r.encoder, val.future),
        "n_train": len(train),
        "n_val": len(val),
    }
    if args.json:
        print(to_json(report, indent=2))
        return 0
    print(
        f"trained {args.size} encoder: {r.steps} steps in {r.seconds:.0f} s (amp {r.amp}); "
        f"best epoch {r.best_epoch}"
    )
    print(
        f"validation ADE {report['val_pooled']['ade']:.3f} m, FDE {report['val_pooled']['fde']:.3f} m "
        f"(untrained ADE {r.untrained_val_ade:.2f} m)"
    )
    for src, ev in per_source.items():
        print(f"  {src:<10} ADE {ev['ade']:.3f} m  FDE {ev['fde']:.3f} m")
    print(f"checkpoint: {r.checkpoint}  fingerprint: {r.encoder.fingerprint}")
    return 0


def register(sub: Any) -> None:
    from .common import add_data_args

    t = sub.add_parser("train-encoder", help="train the Stage-1 trajectory autoencoder (needs torch)")
    add_data_args(t, split="all", what="the trajectories (their logs split 80/20 for validation)")
    t.add_argument("--vocab", default=None, help="optional (N, 8, 3) .npy joining the training set")
    t.add_argument("--size", choices=("small", "paper"), default="small", help="encoder size")
    t.add_argument("--epochs", type=int, default=40, help="the paper's 40 (best validation ADE kept)")
    t.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    t.add_argument("--max-seconds", type=float, default=None, help="stop after this many seconds")
    t.add_argument(
        "--amp", choices=("auto", "bf16", "off"), default="auto", help="bf16 autocast where supported"
    )
    t.add_argument("--lr", type=float, default=2e-4, help="AdamW learning rate (the paper's)")
    t.add_argument("--batch-size", type=int, default=256, help="the paper's batch")
    t.add_argument("--dropout", type=float, default=None, help="dropout (None: the size's default, 0.1)")
    t.add_argument("--mirror", action="store_true", help="add the mirror image of every trajectory")
    t.add_argument("--seed", type=int, default=42, help="seed of the split and the initialisation")
    t.add_argument("--device", default="cpu", help="cpu, cuda[:n] or auto (under torchrun: each rank's GPU)")
    t.add_argument(
        "--resume", action="store_true", help="continue from the newest epoch state in OUT/train-state"
    )
    t.add_argument(
        "--resume-with-changes",
        action="store_true",
        help="resume although training settings differ from the saved state's (not an exact resume)",
    )
    t.add_argument(
        "--out", default=None, help="checkpoint directory (default: $TRAJMEM_CACHE/encoders/stage1-SIZE)"
    )
    t.set_defaults(func=cmd_train_encoder)
