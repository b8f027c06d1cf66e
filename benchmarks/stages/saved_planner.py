"""A bench_selection.py run's saved planner, loaded apart from its training: the run's
configuration and K from its JSON, its memory rebuilt the way the run built it, and the chosen
intent predictor, scene encoder and selection (``<checkpoints>/planner``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

import trajmem


def run_config(path: str) -> tuple[argparse.Namespace, Path, int]:
    """``(the run's configuration, its planner directory, its K)`` from a bench_selection JSON;
    a clear error where the file is no such run or its planner is not saved here."""
    try:
        payload = json.loads(Path(path).read_text())
        config, planner, k = payload["config"], Path(payload["planner"]), int(payload["k"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{path!r} is not the JSON of a bench_selection.py run: {e}") from e
    for part in ("intent", "vector-encoder"):
        if not (planner / part).is_dir():
            raise SystemExit(
                f"the run's planner {str(planner)!r} has no {part}/ (was it saved on this machine?)"
            )
    return argparse.Namespace(**config), planner, k


def memory_of(c: argparse.Namespace, ckpt: Path, workers: int) -> tuple[Any, Any]:
    """The run's memory rebuilt as bench_selection.py builds it (every future of its training
    scenes, keyed by its encoder from ``ckpt / "stage1"``, never retrained): ``(memory,
    encoder)``."""
    import bench_selection  # the script folder is on sys.path

    from stages.scenes import make_splits, memory_encoder, windows
    from trajmem_models.sim import ENVS, split_seeds

    envs = sorted(ENVS)
    seeds: dict = split_seeds(c.train, c.test, envs, n_validation=c.validation, test_start=c.test_seeds)
    if c.roads:
        seeds = bench_selection.on_roads(seeds, envs, 0)
    seeds = {key: v for key, v in seeds.items() if key[1] == "train"}
    split, _, _ = make_splits(seeds, ("train",), c.duration, workers)
    tr_w = windows(split["train"], 1)
    enc, _ = memory_encoder(c, tr_w, ckpt / "stage1", reuse_only=True)
    logs = np.concatenate([[sc.name] * len(t) for sc, t, _ in tr_w])
    fut = np.concatenate([w.future for _, _, w in tr_w])
    return trajmem.TrajectoryMemory.build(fut, enc, metadata={"log": logs}, progress=False), enc


def planner_parts(planner: Path, enc: Any) -> tuple[Any, Any, tuple[Any, Any, float], str]:
    """``(intent predictor, vector scene encoder, (fused scorer, calibrated gate, τ), recipe
    name)`` of the saved planner: the recipe with geometry where the run saved one, else the
    cross-fit recipe. The predictor refuses a memory encoder other than its own."""
    from stages.selection import GEO
    from trajmem_models.intent import IntentPredictor
    from trajmem_models.scorer.fused import load_selection
    from trajmem_models.vector_scene import VectorSceneEncoder

    pred = IntentPredictor.load(planner / "intent", trajectory_fingerprint=enc.fingerprint)
    vec = VectorSceneEncoder.load(planner / "vector-encoder")
    geo = (planner / "selection-geometry").is_dir()
    selection = load_selection(planner / ("selection-geometry" if geo else "selection-cross-fit"))
    return pred, vec, selection, GEO if geo else "cross-fit"
