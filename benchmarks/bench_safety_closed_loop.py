"""The safety filter's fallbacks in closed loop, without a learned model: constant-velocity
retrieval behind the safety filter, where every candidate collides taking the least-risk
candidate or braking along its path, against IDM/MOBIL at the same period.

    python benchmarks/bench_safety_closed_loop.py --envs highway --episodes 10   # ~20 min, 2 cores
    python benchmarks/bench_safety_closed_loop.py --roads --episodes 50          # new roads

Two processes share 2 cores: drive half the environments each from one memory of all four,
``--envs highway merge --memory-envs highway intersection merge roundabout`` and the rest.

The memory: every future of ``--train`` training scenes per environment (Fourier keys, no
training; on training roads with ``--roads``). Drivers: constant-velocity retrieval at K = 1;
the same query's top ``--k`` behind :class:`trajmem_models.safety.SafetyFilter` (every
candidate tracked from the ego state against constant-velocity forecasts of the live agents;
τ = 0.2) with the least-risk fallback (the candidate whose first contact comes last) and with
the brake fallback (``RetrievalPlanner(fallback="brake")``: that candidate's path re-timed to
brake at the mildest deceleration that touches nothing); IDM/MOBIL at its native 0.1 s.
Episodes: held-out traffic seeds (on test roads with ``--roads``), replanning every
``--replan`` s; 95 % intervals over episodes. It isolates what the fallback does from what a
learned predictor and scorer do (``bench_selection.py --closed-loop`` drives those). Writes
``results/bench_safety_closed_loop.json`` and a plot of collisions per km.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from _common import RESULTS, print_table, write_json  # the script folder is on sys.path
from stages.scenes import closed_loop_episodes, make_splits, windows
from stages.sim_planner import cv_behind_safety, drive_all, plot_collisions, with_intervals

import trajmem

SHOWN = ("collisions_per_km", "collided", "offroad_s", "completion", "route_completion")


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="+", default=None, help="the environments driven (default: every one)")
    ap.add_argument(
        "--memory-envs", nargs="+", default=None, help="the environments the memory holds (default: --envs)"
    )
    ap.add_argument("--episodes", type=int, default=10, help="episodes per environment")
    ap.add_argument("--train", type=int, default=200, help="training scenes per environment (the memory)")
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--replan", type=float, default=0.1)
    ap.add_argument("--duration", type=float, default=20.0, help="episode length (s)")
    ap.add_argument(
        "--roads", action="store_true", help="procedural roads: memory on training, episodes on test roads"
    )
    ap.add_argument("--test-seeds", type=int, default=300000, metavar="START")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def drivers(mem: Any, enc: Any, k: int) -> dict[str, Any]:
    """Constant-velocity retrieval at K = 1, and its top ``k`` behind the safety filter with
    the least-risk and the brake fallback."""
    from trajmem_models.planner import RetrievalPlanner
    from trajmem_models.sim.closed_loop import RetrievalDriver

    cv = trajmem.ConstantVelocityProducer(enc)
    out: dict[str, Any] = {
        "constant-velocity retrieval, K=1": RetrievalDriver(RetrievalPlanner(cv, mem, k=1))
    }
    for fallback in ("least_risk", "brake"):
        name = f"constant-velocity retrieval + safety filter, {fallback.replace('_', '-')} fallback, K={k}"
        out[name] = cv_behind_safety(cv, mem, k, fallback)
    return out


def main(argv: list[str] | None = None) -> dict:
    from trajmem_models.sim import ENVS, split_seeds
    from trajmem_models.sim.roads import road_seeds

    a = parse(argv)
    envs = a.envs or sorted(ENVS)
    mem_envs = sorted(a.memory_envs or envs)
    seeds: dict = split_seeds(a.train * len(mem_envs), 0, mem_envs)
    if a.roads:
        seeds = {
            key: list(zip(v, road_seeds("train", len(v)))) for key, v in seeds.items() if key[1] == "train"
        }
    split, _, skipped = make_splits(seeds, ("train",), 12.0, a.workers)
    fut = np.concatenate([w.future for _, _, w in windows(split["train"], 1)])
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(fut, enc, progress=False)
    k = min(a.k, len(mem))
    print(f"memory: {len(mem)} windows of {len(split['train'])} training scenes", flush=True)
    episodes = closed_loop_episodes(envs, a.episodes, a.roads, a.test_seeds)
    out = Path(a.out) if a.out else RESULTS / "bench_safety_closed_loop.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    rows, _ = drive_all(drivers(mem, enc, k), episodes, a.duration, (a.replan,), out.parent)
    print_table([with_intervals(r) for r in rows], ["env", "driver", "episodes", *SHOWN])
    plot = plot_collisions(rows, out.with_suffix(".png"))
    payload = {"config": vars(a), "memory_windows": len(mem), "skipped_scenes": skipped, "episodes": episodes,
               "rows": rows, "plot": str(plot) if plot else None}  # fmt: skip
    write_json("bench_safety_closed_loop", payload, str(out))
    return payload


if __name__ == "__main__":
    main()
