"""Plug your own scorer and gate into the retrieval planner: anything with
``score(candidates, context) -> (B, K)`` is a Reranker, anything with
``failure_probability(candidates, context) -> (B, K)`` a Gate.

Needs: the core install only (the planner of trajmem_models composes numpy components).

    python examples/custom_reranker_gate.py
"""

import numpy as np

import trajmem
from trajmem_models.planner import RetrievalPlanner


class ComfortScorer:
    """Prefers candidates whose first pose matches the ego's current speed."""

    def score(self, candidates: trajmem.SearchResult, context: dict) -> np.ndarray:
        v0 = np.linalg.norm(candidates.trajectories[:, :, 0, :2], axis=-1) / 0.5  # (B, K) m/s
        return -np.abs(v0 - context["speed"][:, None])


class LateralGate:
    """Rejects candidates that end more than ``limit`` metres to either side."""

    def __init__(self, limit: float = 6.0) -> None:
        self.limit = limit

    def failure_probability(self, candidates: trajmem.SearchResult, context: dict) -> np.ndarray:
        return (np.abs(candidates.trajectories[:, :, -1, 1]) > self.limit).astype(float)


enc = trajmem.encoders.FourierEncoder()
s = trajmem.synth.generate(10_000, seed=42)
mem = trajmem.TrajectoryMemory.build(s.future, enc, metadata={"log": s.log}, progress=False)
scenes = trajmem.synth.generate(100, seed=7)
producer = trajmem.ConstantVelocityProducer(enc)
assert isinstance(ComfortScorer(), trajmem.Reranker) and isinstance(LateralGate(), trajmem.Gate)

plain = RetrievalPlanner(producer, mem, k=50).plan(scenes)
mine = RetrievalPlanner(producer, mem, k=50, scorer=ComfortScorer(), gate=LateralGate(), tau=0.5)
plan = mine.plan(scenes, {"speed": scenes.speed})
for name, p in (("retrieval top-1", plain), ("custom scorer + gate", plan)):
    ade = np.linalg.norm(p.trajectory[..., :2] - scenes.future[..., :2], axis=-1).mean()
    print(f"{name}: ADE {ade:.2f} m, fell back in {int(p.fell_back.sum())} scenes")
