"""Scenes by split, their windows, labels from worker processes, and the memory's encoder: what
the simulated-scene benchmarks share."""

from __future__ import annotations

import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

import trajmem

#: the built-in evaluator's fields every benchmark row reports
SUB = ("nc", "dac", "ttc", "c", "ep", "pdms")

# -- labelling in worker processes ------------------------------------------------------------
_SCENES: dict = {}
_PATHS: dict[str, str] = {}


def _init_worker(paths: dict[str, str]) -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    _PATHS.update(paths)


def _label_job(job: tuple[str, np.ndarray, np.ndarray]) -> dict:
    from trajmem_models.labels import PDMEvaluator, load_scene

    name, times, cands = job
    if name not in _SCENES:
        _SCENES.clear()  # one scene at a time per worker: memory stays flat
        _SCENES[name] = load_scene(_PATHS[name])
    sc = _SCENES[name]
    ev = PDMEvaluator([sc])
    labs = [ev.label_one(sc, int(t), cands[i]) for i, t in enumerate(times)]
    return {
        "labels": {f: np.stack([x[f] for x in labs]) for f in SUB},
        "human": {f: np.array([x["_human"][f] for x in labs]) for f in SUB},
    }


class Labeller:
    """The built-in evaluator over a pool of processes; counts candidates and seconds.
    ``labeller([(scene name, times (n,), candidates (n, K, 8, 3)), ...])`` → per job
    ``{"labels": {field: (n, K)}, "human": {field: (n,)}}``."""

    def __init__(self, paths: dict[str, str], workers: int) -> None:
        self.pool = ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(paths,))
        self.n, self.seconds = 0, 0.0

    def __call__(self, jobs: list[tuple[str, np.ndarray, np.ndarray]]) -> list[dict]:
        t0 = time.perf_counter()
        out = list(self.pool.map(_label_job, jobs, chunksize=4))
        self.seconds += time.perf_counter() - t0
        self.n += sum(int(np.prod(c.shape[:2])) for _, _, c in jobs)
        return out

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)


# -- scenes -----------------------------------------------------------------------------------
def _gen(job: tuple[str, list[tuple[int, int | None]], float]) -> list[str | None]:
    """The cached scene paths of ``job``'s seeds; ``None`` for a seed that has no scene."""
    from trajmem_models.sim import generate_scenes
    from trajmem_models.sim.highway import UnusableSceneError

    env, seeds, duration = job
    out: list[str | None] = []
    for s, road in seeds:
        try:
            made = generate_scenes(env, 1, seed=s, duration_s=duration, progress=False, road_seed=road)
            out.append(str(made[0]))
        except UnusableSceneError:
            out.append(None)
    return out


def make_splits(
    seeds: dict[tuple[str, str], list], splits: tuple[str, ...], duration: float, workers: int
) -> tuple[dict[str, list], dict[str, str], list[str]]:
    """The scenes of every ``(env, split)`` seed list (made in ``workers`` processes, cached in
    ``$TRAJMEM_CACHE/sim``): ``({split: [Scene, ...]}, {scene name: path}, skipped names)``; a
    seed whose scene highway-env cannot give (every vehicle crashed) is skipped, by name. A
    seed is a traffic seed on highway-env's own road, or a ``(traffic seed, road seed)`` pair on that
    procedural road (:mod:`trajmem_models.sim.roads`)."""
    from trajmem_models.labels import load_scene
    from trajmem_models.sim import scene_name

    envs = sorted({env for env, _ in seeds})
    pairs = {
        key: [(s, None) if isinstance(s, int) else (int(s[0]), s[1]) for s in v] for key, v in seeds.items()
    }
    jobs = [
        (env, pairs[(env, w)][i::workers], duration) for env in envs for w in splits for i in range(workers)
    ]
    with ProcessPoolExecutor(workers) as pool:
        got = [p for part in pool.map(_gen, jobs) for p in part]
    names = [scene_name(env, s, r) for (env, part, _) in jobs for s, r in part]
    skipped = sorted(n for n, p in zip(names, got) if p is None)
    if skipped:
        print(f"skipped {len(skipped)} seeds without a scene (every vehicle crashed): {skipped}", flush=True)
    paths = [p for p in got if p is not None]
    scenes = {sc.name: sc for sc in map(load_scene, paths)}
    split = {
        w: [scenes[n] for env in envs for s, r in pairs[(env, w)] if (n := scene_name(env, s, r)) in scenes]
        for w in splits
    }
    return split, {sc.name: p for sc, p in zip(scenes.values(), paths)}, skipped


def closed_loop_episodes(
    envs: list[str], n: int, roads: bool, test_start: int
) -> list[tuple[str, int, int | None]]:
    """``n`` closed-loop episodes per environment: held-out traffic seeds (from ``test_start``),
    each on a test road of its own with ``roads``, else on the environment's own road."""
    from trajmem_models.sim import split_seeds
    from trajmem_models.sim.roads import road_seeds

    seeds = split_seeds(0, n * len(envs), envs, test_start=test_start)
    test_roads = road_seeds("test", n) if roads else [None] * n
    return [(env, s, road) for env in envs for s, road in zip(seeds[(env, "test")][:n], test_roads)]


def windows(scene_list: list, stride: int) -> list[tuple[Any, np.ndarray, Any]]:
    """``(scene, times, SceneWindows)`` of every ``stride``-th eligible time of each scene that
    has one."""
    from trajmem_models.labels.job import SceneWindows

    return [(sc, t, SceneWindows(sc, t)) for sc in scene_list if len(t := sc.eligible_times()[::stride])]


# -- the memory's encoder ---------------------------------------------------------------------
def memory_encoder(a: Any, tr_w: list, directory: Path, *, reuse_only: bool = False) -> tuple[Any, dict]:
    """The memory's trajectory encoder: Fourier keys (``a.keys == "fourier"``), or a small
    Stage-1 encoder trained on the training scenes' futures (a twentieth of the scenes
    validates; dropout 0, lr 2e-3, batch 256, float32: the recipe of benchmarks/README's best
    small encoder; ``a.stage1_epochs`` epochs), reused from ``directory`` when it was trained
    with the same recipe on the same scenes (``reuse_only``: never trains, a clear error where
    ``directory`` holds no such encoder). Returns ``(encoder, training info)``."""
    from trajmem.encoders import TrainConfig, TrajectoryEncoder, TrajectoryEncoderConfig, train_autoencoder
    from trajmem_models.sim.highway import EXPORT_VERSION

    if a.keys == "fourier":
        return trajmem.encoders.FourierEncoder(), {"keys": "fourier"}
    names = [sc.name for sc, _, _ in tr_w]
    held = {n for i, n in enumerate(sorted(names)) if i % 20 == 0}
    tr = np.concatenate([w.future for sc, _, w in tr_w if sc.name not in held])
    va = np.concatenate([w.future for sc, _, w in tr_w if sc.name in held])
    cfg = TrajectoryEncoderConfig.small(dropout=0.0)
    tc = TrainConfig(epochs=a.stage1_epochs, lr=2e-3, batch_size=256, amp="off")
    recipe = {
        "config": cfg.to_json(),
        "train": {k: getattr(tc, k) for k in ("epochs", "lr", "batch_size", "seed")},
        "scenes": hashlib.sha256("\n".join(names).encode()).hexdigest()[:16],
        "export_version": EXPORT_VERSION,  # scenes of another export are other scenes
        "n_train": len(tr),
    }
    meta = directory / "config.json"
    if meta.exists() and json.loads(meta.read_text()).get("training", {}).get("recipe") == recipe:
        print(f"stage 1: reusing {directory}", flush=True)
        return TrajectoryEncoder.load(directory), json.loads(meta.read_text())["training"]
    if reuse_only:
        raise SystemExit(
            f"{str(directory)!r} holds no Stage-1 encoder trained on these scenes with this recipe"
        )
    r = train_autoencoder(tr, va, config=cfg, train_config=tc, progress=True)
    info = {**r.summary(), "recipe": recipe}
    r.encoder.save(directory, extra={"training": info})
    print(
        f"stage 1: val ADE {r.untrained_val_ade:.2f} -> {r.best_val_ade:.3f} m in {r.seconds:.0f} s",
        flush=True,
    )
    return r.encoder, info
