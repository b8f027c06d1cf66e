"""The ``trajmem-models`` command: feature caches and intent-predictor training.

    trajmem-models features --frames DATA/kitti_frames --out kitti.h5
    trajmem-models train-intent --frames DATA/kitti_frames --features kitti.h5 \\
        --encoder ~/.cache/trajmem/encoders/stage1-small --out ckpt/
    torchrun --nproc_per_node 2 -m trajmem_models.cli train-intent ...   # DDP, gloo on the CPU
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from trajmem.cli import version_text
from trajmem.cli.common import emit, finish_parser, run, table, to_json
from trajmem.errors import ConfigError, TrajmemError
from trajmem.producers import PRODUCERS


def _backbone(name: str, random_init: bool = False):

    from .backbones import VJEPA2Backbone

    if name == "small":
        return VJEPA2Backbone.small()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bb = VJEPA2Backbone.from_pretrained(name, random_init=random_init)
    for w in caught:
        print(f"WARNING: {w.message}", file=sys.stderr)
    return bb


def cmd_features(a) -> int:
    from .backbones import preprocess_frames
    from .feature_cache import AugmentConfig, build_feature_cache
    from .kitti import load_kitti_frames

    s = load_kitti_frames(a.frames)
    bb = _backbone(a.backbone, a.random_init)
    px = preprocess_frames(s.frames, crop_size=bb.crop_size, mode=a.resize)
    build_feature_cache(
        a.out,
        bb,
        s.ids,
        lambda i: px[i],
        augment=AugmentConfig(n_augmented=a.views),
        dtype=a.dtype,
        shard_size=a.shard_size,
        device=a.device,
        progress=not a.quiet,
    )
    report = {"samples": len(s.ids), "views": a.views + 1, "out": str(a.out), "backbone": bb.name,
              "pretrained": bb.pretrained}  # fmt: skip
    return emit(args=a, report=report, text=f"{len(s.ids)} samples x {a.views + 1} views -> {a.out} "
                f"(backbone {bb.name}, pretrained {bb.pretrained})")  # fmt: skip


def cmd_train_intent(a) -> int:
    import torch.distributed as dist

    from trajmem import torch_runtime as rt
    from trajmem.encoders import TrajectoryEncoder

    from .feature_cache import FeatureCache
    from .intent import IntentConfig
    from .kitti import load_kitti_frames
    from .training import IntentSamples, IntentTrainConfig, train_intent

    rt.init_distributed(a.device)  # under torchrun: NCCL on CUDA, gloo on the CPU
    s = load_kitti_frames(a.frames)
    enc = TrajectoryEncoder.load(a.encoder)
    cache = FeatureCache(a.features)
    tr = np.where(s.sequence == a.train_seq)[0]
    va = np.where(s.sequence != a.train_seq)[0]
    cfg = (
        IntentConfig.small(scene_dim=cache.token_dim, latent_dim=enc.latent_dim, use_images=not a.no_images)
        if a.size == "small"
        else IntentConfig(scene_dim=cache.token_dim, latent_dim=enc.latent_dim, use_images=not a.no_images)
    )
    r = train_intent(
        IntentSamples(ids=s.ids, history=s.history, command=s.command, future=s.future),
        tr,
        va,
        trajectory_encoder=enc,
        cache=cache,
        config=cfg,
        train_config=IntentTrainConfig(
            lr=a.lr, epochs=a.epochs, steps=a.steps, batch_size=a.batch_size, amp=a.amp, keep=a.keep
        ),
        device=a.device,
        run_dir=Path(a.out) / "train-state",
        resume=a.resume or a.resume_with_changes,
        resume_with_changes=a.resume_with_changes,
        progress=not a.quiet,
    )
    rank = dist.get_rank() if dist.is_initialized() else 0
    if rank == 0:
        r.predictor.save(a.out)
        report = {**r.summary(), "checkpoint": str(a.out), "backbone_pretrained": cache.pretrained}
        print(to_json(report) if a.json else table(report))
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


def default_memory(data: str | Path) -> tuple[Any, Any]:
    """The memory the label job uses by default: the nuPlan vocabulary and every real window of
    the data directory ``data`` (``vocab_nuplan_8192.npy``, ``real_windows.npz``), Fourier keys
    (no nuScenes log is in it). ``(memory, encoder)``."""
    import trajmem

    data = Path(data)
    w = trajmem.data.load_windows(data / "real_windows.npz")
    vocab = np.load(data / "vocab_nuplan_8192.npy", allow_pickle=False).astype(np.float32)
    enc = trajmem.encoders.FourierEncoder()
    traj = np.concatenate([vocab, w.future])
    return trajmem.TrajectoryMemory.build(traj, enc, progress=False), enc


def cmd_label(a) -> int:
    import trajmem
    from trajmem.producers import by_name as producer_by_name

    from .labels import load_scenes
    from .labels.job import label_scenes

    if not a.memory and not a.data:  # said before any work
        raise ConfigError(
            "label needs --memory MEMORY, or --data DIR (or $TRAJMEM_DATA) holding the default memory's "
            "real_windows.npz and vocab_nuplan_8192.npy"
        )
    scenes = load_scenes(a.scenes)
    if a.memory:
        mem = trajmem.TrajectoryMemory.load(a.memory)
        enc = trajmem.encoders.from_config(mem.encoder_config)  # type: ignore[arg-type]
    else:
        mem, enc = default_memory(a.data)
    producer = producer_by_name(a.producer, enc, mem)
    if a.evaluator == "navsim":
        from .labels.navsim_scorer import NavsimScorer

        evaluator = NavsimScorer(scenes)
    else:
        evaluator = None  # the built-in PDMEvaluator
    labels, timing = label_scenes(
        scenes,
        mem,
        producer,
        k=a.k,
        evaluator=evaluator,
        stride=a.stride,
        progress=not a.quiet,
        producer_name=a.producer,
    )
    labels.save(a.out)
    report = {"out": a.out, "scene_times": len(labels.t), "k": a.k, "producer": a.producer, **timing}
    print(to_json(report) if a.json else table(report))
    return 0


def cmd_train_selection(a) -> int:
    """Train the scene scorer and the feasibility gate from a label file and the scenes it was
    made from; checkpoints go to $TRAJMEM_CACHE/selection/<name> (or --out)."""
    from pathlib import Path

    import torch

    from trajmem.cache import cache_dir
    from trajmem.torch_runtime import latest_state as rt_latest

    from .labels import load_scenes
    from .labels.job import SceneWindows
    from .labels.store import LabelSet
    from .scorer import (
        ScorerConfig,
        SelectionData,
        SelectionTrainConfig,
        save_module,
        train_gate,
        train_scorer,
    )
    from .vector_scene import VectorSceneConfig, VectorSceneEncoder

    scenes = {s.name: s for s in load_scenes(a.scenes)}
    labels = LabelSet.load(a.labels)
    vec = VectorSceneEncoder(VectorSceneConfig(width=a.width))
    names = sorted(set(labels.scene.tolist()))
    val_scene = a.val_scene or names[-1]
    if val_scene not in names:
        raise TrajmemError(f"--val-scene {val_scene!r} has no labels; have {names}")

    def data(sel: np.ndarray) -> SelectionData:
        toks, speed, cmd = [], [], []
        for name in np.unique(labels.scene[sel]):
            rows = np.where(sel & (labels.scene == name))[0]
            with torch.no_grad():
                toks.append(vec.tokens(vec.featurize(scenes[name], labels.t[rows])))
            w = SceneWindows(scenes[name], labels.t[rows])  # type: ignore[arg-type]
            speed.append(w.speed)
            cmd.append(w.command)
        order = np.concatenate([np.where(sel & (labels.scene == n))[0] for n in np.unique(labels.scene[sel])])
        return SelectionData(
            traj=torch.as_tensor(labels.candidates[order]),
            labels={k: torch.as_tensor(v[order]) for k, v in labels.scores.items()},
            speed=torch.as_tensor(np.concatenate(speed)),
            command=torch.as_tensor(np.concatenate(cmd)),
            scene=torch.cat(toks),
        )

    val = labels.scene == val_scene
    tr, va = data(~val), data(val)
    tc = SelectionTrainConfig(steps=a.steps, batch_size=a.batch_size)
    cfg = ScorerConfig(scene_dim=vec.token_dim, width=a.width, layout=a.scorer_layout)
    out = Path(a.out) if a.out else cache_dir("selection", Path(a.labels).stem, create=False)
    states = out / "train-state"
    scorer, s_info = train_scorer(tr, va, cfg=cfg, tc=tc, device=a.device, run_dir=states / "scorer",
                                  resume=a.resume, progress=not a.quiet)  # fmt: skip
    gate, g_info = train_gate(
        scorer,
        tr,
        va,
        target=a.gate_target,
        tc=SelectionTrainConfig(
            steps=a.steps, batch_size=a.batch_size, epochs=(8, 0), lr=3e-4, ego_lr=3e-4, weight_decay=1e-3
        ),
        device=a.device,
        run_dir=states / "gate",
        resume=a.resume and rt_latest(states / "gate") is not None,
        progress=not a.quiet,
    )
    prov = {
        "labels": str(a.labels),
        "label_provenance": labels.provenance,
        "val_scene": val_scene,
        "vector_encoder": vec.identity,
        "vector_encoder_fingerprint": vec.fingerprint,
    }
    from dataclasses import asdict

    save_module(scorer, out / "scorer", {"config": asdict(cfg), "training": s_info, **prov})
    save_module(gate, out / "gate", {"hidden": 256, "training": g_info, **prov})
    report = {"out": str(out), "scorer": s_info, "gate": g_info}
    print(to_json(report) if a.json else table(report))
    return 0


def cmd_sim(a) -> int:
    from .sim import generate_scenes

    envs = list(a.env)
    written = []
    for env in envs:
        out = None if a.out is None else Path(a.out) / env
        written += generate_scenes(
            env, a.scenes, seed=a.seed, out=out, duration_s=a.duration, progress=not a.quiet
        )
    folders = sorted({str(p.parent) for p in written})
    report = {"scenes": len(written), "envs": envs, "seed": a.seed, "folders": folders}
    print(to_json(report) if a.json else f"{len(written)} scenes ({', '.join(envs)}, seed {a.seed}) -> "
          + ", ".join(folders))  # fmt: skip
    return 0


def cmd_render(a) -> int:
    from .labels import load_scenes
    from .topdown import TopDownConfig, write_camera_samples

    cfg = TopDownConfig(size=a.size, meters=a.meters, ego_row=a.ego_row)
    scenes = load_scenes(a.scenes)
    s = write_camera_samples(scenes, a.out, stride=a.stride, cfg=cfg, progress=not a.quiet)
    splits = {str(k): int(v) for k, v in zip(*np.unique(s.sequence.astype(str), return_counts=True))}
    report = {"scenes": len(scenes), "samples": len(s.ids), "splits": splits, "out": str(a.out)}
    return emit(args=a, report=report, text=f"{len(s.ids)} samples of {len(scenes)} scenes "
                f"({', '.join(f'{k}: {v}' for k, v in splits.items())}) -> {a.out}")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trajmem-models", description="trajmem's learned components")
    p.add_argument("--version", action="version", version=version_text("trajmem-models"))
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser(
        "features", help="cache frozen-backbone tokens of camera samples (clean + augmented views)"
    )
    f.add_argument("--frames", required=True, help="a kitti_frames directory")
    f.add_argument(
        "--backbone", default="small", help="'small' (random) or a V-JEPA 2 checkpoint name / path"
    )
    f.add_argument(
        "--random-init",
        action="store_true",
        help="where the named weights cannot be found: a random backbone of their size (else an error)",
    )
    f.add_argument("--views", type=int, default=4, help="augmented views per sample (default 4)")
    f.add_argument(
        "--resize",
        choices=("crop", "resize"),
        default="crop",
        help="crop: V-JEPA 2's shortest-edge resize + centre crop; resize: the paper's plain resize",
    )
    f.add_argument(
        "--dtype",
        choices=("float16", "bfloat16", "float32"),
        default="float16",
        help="dtype of the cached tokens",
    )
    f.add_argument("--shard-size", type=int, default=None, help="samples per cache file (a sharded cache)")
    f.add_argument("--device", default="cpu", help="where the backbone runs: cpu, cuda[:n] or auto")
    f.add_argument("--out", required=True, help="the feature cache to write (.h5)")
    f.set_defaults(func=cmd_features)
    t = sub.add_parser("train-intent", help="train the intent predictor (runs under torchrun too)")
    t.add_argument("--frames", required=True, help="a kitti_frames directory")
    t.add_argument("--features", required=True, help="its feature cache (trajmem-models features)")
    t.add_argument("--encoder", required=True, help="a Stage-1 checkpoint directory")
    t.add_argument("--out", required=True, help="checkpoint directory (training states in OUT/train-state)")
    t.add_argument("--train-seq", default="06", help="KITTI sequence to train on; the other validates")
    t.add_argument("--size", choices=("small", "paper"), default="small", help="predictor size")
    t.add_argument("--no-images", action="store_true", help="history and command only (no image tokens)")
    t.add_argument("--epochs", type=int, default=10, help="the paper's 10 (default)")
    t.add_argument("--steps", type=int, default=None, help="optimizer steps in all, instead of epochs")
    t.add_argument("--lr", type=float, default=1e-5, help="AdamW learning rate (the paper's)")
    t.add_argument("--batch-size", type=int, default=8, help="per process (the paper's 8 per GPU)")
    t.add_argument(
        "--keep",
        choices=("last", "best"),
        default="last",
        help="checkpoint kept: the last epoch's (the paper's) or the best",
    )
    t.add_argument("--device", default="cpu", help="cpu, cuda[:n] or auto (under torchrun: each rank's GPU)")
    t.add_argument("--resume", action="store_true", help="continue from the newest state in OUT/train-state")
    t.add_argument(
        "--resume-with-changes",
        action="store_true",
        help="resume although training settings differ from the saved state's (not an exact resume)",
    )
    t.add_argument(
        "--amp", choices=("auto", "bf16", "off"), default="auto", help="bf16 autocast where supported"
    )
    t.set_defaults(func=cmd_train_intent)
    lb = sub.add_parser("label", help="label the top-K candidates of every eligible scene time (PDM-style)")
    lb.add_argument("--scenes", required=True, help="a directory of scene-*.npz files")
    lb.add_argument(
        "--memory", default=None, help="a saved memory; default: nuPlan vocabulary + real windows of --data"
    )
    lb.add_argument(
        "--data",
        default=os.environ.get("TRAJMEM_DATA"),
        help="the data directory holding the default memory's real_windows.npz and "
        "vocab_nuplan_8192.npy (default: $TRAJMEM_DATA)",
    )
    lb.add_argument(
        "--producer", choices=PRODUCERS, default="constant_velocity", help="how a scene time becomes a query"
    )
    lb.add_argument("--k", type=int, default=300, help="neighbours (candidates) per scene time")
    lb.add_argument("--stride", type=int, default=1, help="label every STRIDE-th eligible time")
    lb.add_argument(
        "--evaluator",
        choices=("builtin", "navsim"),
        default="builtin",
        help="builtin: trajmem's port of NAVSIM's scorer (fast, no NAVSIM needed); navsim: NAVSIM's own",
    )
    lb.add_argument("--out", required=True, help="the label file to write (.h5)")
    lb.set_defaults(func=cmd_label)
    sm = sub.add_parser("sim", help="simulate scenes in highway-env and write them as trajmem scenes")
    sm.add_argument(
        "--env",
        action="append",
        required=True,
        choices=("highway", "merge", "roundabout", "intersection"),
        help="an environment (repeat for several)",
    )
    sm.add_argument("--scenes", type=int, required=True, help="scenes per environment (seeds SEED..SEED+N-1)")
    sm.add_argument("--seed", type=int, default=0, help="first seed (the split by seed follows it)")
    sm.add_argument("--duration", type=float, default=20.0, help="seconds per scene (10 Hz)")
    sm.add_argument(
        "--out",
        default=None,
        help="directory to write into, one folder per environment: OUT/<env>/scene-*.npz "
        "(default: $TRAJMEM_CACHE/sim/<env>)",
    )

    sm.set_defaults(func=cmd_sim)
    rd = sub.add_parser(
        "render",
        help="top-down frames of recorded scenes as camera samples (for `features`, `train-intent`)",
    )
    rd.add_argument("--scenes", required=True, help="a directory of scene-*.npz files (`sim` writes them)")
    rd.add_argument("--out", required=True, help="camera-samples directory to write (PNGs + index.npz)")
    rd.add_argument("--stride", type=int, default=1, help="every STRIDE-th eligible time becomes a sample")
    rd.add_argument("--size", type=int, default=128, help="pixels per side")
    rd.add_argument("--meters", type=float, default=64.0, help="metres across the view")
    rd.add_argument("--ego-row", type=float, default=0.75, help="the ego's row, a fraction of the height")
    rd.set_defaults(func=cmd_render)
    ts = sub.add_parser("train-selection", help="train the scene scorer and the feasibility gate from labels")
    ts.add_argument("--scenes", required=True, help="the scene-*.npz directory the labels were made from")
    ts.add_argument("--labels", required=True, help="a label file written by `trajmem-models label`")
    ts.add_argument(
        "--val-scene", default=None, help="scene that chooses the checkpoints (default: the last)"
    )
    ts.add_argument("--steps", type=int, default=None, help="optimizer steps in all (default: the epochs)")
    ts.add_argument("--batch-size", type=int, default=32, help="the paper's batch")
    ts.add_argument(
        "--gate-target",
        choices=("dac", "nc+dac"),
        default="dac",
        help="what the gate learns to reject (paper: DAC)",
    )
    ts.add_argument("--device", default="cpu", help="cpu, cuda[:n] or auto")
    ts.add_argument(
        "--resume", action="store_true", help="continue from the newest states in OUT/train-state"
    )
    ts.add_argument("--width", type=int, default=64, help="width of the vector scene encoder and the scorer")
    ts.add_argument(
        "--scorer-layout",
        choices=("decoder", "single-head"),
        default="decoder",
        help="decoder: candidate self- + cross-attention blocks; single-head: one single-head "
        "cross-attention per candidate and an MLP head per metric (CLOVER's layout, as we read it)",
    )
    ts.add_argument("--out", default=None, help="default: $TRAJMEM_CACHE/selection/<labels name>")
    ts.set_defaults(func=cmd_train_selection)
    finish_parser(p, sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    if not (sys.argv[1:] if argv is None else argv):
        parser.print_help()  # a bare ``trajmem-models``: what it can do
        return 0
    return run("trajmem-models", parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
