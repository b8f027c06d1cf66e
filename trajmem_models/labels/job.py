"""Labelling the top-K candidates of every eligible scene time (2 s of history, 4 s of future)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from trajmem.util import bar_disable

from ..scene.scene import Scene
from .pdm import FIELDS, PDMEvaluator
from .store import LabelSet


class SceneWindows:
    """The scene inputs of trajmem's baseline producers for a batch of scene times. The driving
    command: the route's where the scene records one per step (``meta["route_command"]``:
    simulated scenes, the rule closed loop drives with), else :func:`command_of` the logged
    future (docs/conventions.md, "Driving commands")."""

    def __init__(self, scene: Scene, times: Sequence[int]) -> None:
        w = [scene.window(int(t)) for t in times]
        self.history = np.stack([x[0] for x in w])
        self.future = np.stack([x[1] for x in w])
        self.speed = np.array([x[2] for x in w], np.float32)
        route = (scene.meta or {}).get("route_command")
        if route is not None and len(route) == scene.n_steps:
            self.command = np.asarray(route, np.int64)[np.asarray(times, np.int64)]
        else:
            self.command = np.array([command_of(f) for f in self.future])


def command_of(future: np.ndarray, threshold_m: float = 2.0) -> int:
    """NAVSIM-style command from the future (y at 4 s): 0 left, 1 straight, 2 right."""
    y = float(future[-1, 1])
    return 0 if y > threshold_m else 2 if y < -threshold_m else 1


def label_scenes(
    scenes: Sequence[Scene],
    memory: Any,
    producer: Any,
    *,
    k: int = 300,
    evaluator: Any = None,
    stride: int = 1,
    progress: bool = True,
    producer_name: str | None = None,
) -> tuple[LabelSet, dict[str, float]]:
    """Retrieve the top-``k`` of ``producer``'s query for every eligible time of every scene
    (every ``stride``-th) and label them. Returns the labels and timing (candidates/s)."""
    evaluator = evaluator or PDMEvaluator(scenes)
    plan = [(s, int(t)) for s in scenes for t in s.eligible_times()[::stride]]
    names, ts, ids, cands = [], [], [], []
    scores = {f: [] for f in FIELDS}  # type: ignore[var-annotated]
    human = {f: [] for f in FIELDS}  # type: ignore[var-annotated]
    label_s = 0.0
    bar = tqdm(total=len(plan), desc="label", unit="scene-time", disable=bar_disable(progress))
    for scene in scenes:
        times = [t for s, t in plan if s is scene]
        if not times:
            continue
        batch = SceneWindows(scene, times)
        res = memory.search(producer.produce(batch), k)
        for i, t in enumerate(times):
            t0 = time.perf_counter()
            r = evaluator.label_one(scene, t, res.trajectories[i])
            label_s += time.perf_counter() - t0
            for f in FIELDS:
                scores[f].append(r[f])
                human[f].append(r["_human"][f])
            names.append(scene.name)
            ts.append(t)
            ids.append(res.ids[i])
            cands.append(res.trajectories[i])
            bar.update(1)
    bar.close()
    prov = {
        "memory_fingerprint": memory.fingerprint,
        "memory_size": len(memory),
        "k": int(k),
        "producer": producer_name or type(producer).__name__,
        "evaluator": evaluator.version,
        "history_s": 2.0,
        "future_s": 4.0,
        "stride": int(stride),
    }
    try:
        from trajmem.index.files import keys_digest

        prov["memory_keys_digest"] = keys_digest(memory.keys)
    except Exception:  # pragma: no cover - provenance is best effort beyond the fingerprint
        pass
    ls = LabelSet(
        scene=np.array(names),
        t=np.array(ts, np.int64),
        ids=np.stack(ids),
        candidates=np.stack(cands).astype(np.float32),
        scores={f: np.stack(v).astype(np.float32) for f, v in scores.items()},
        human={f: np.array(v, np.float32) for f, v in human.items()},
        provenance=prov,
    )
    n = len(names) * k
    return ls, {"candidates": n, "label_seconds": label_s, "candidates_per_s": n / max(label_s, 1e-9)}
