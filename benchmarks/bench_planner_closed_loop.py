"""The planner a selection run chose, in closed loop: constant-velocity retrieval, intent@1,
the full planner and the full planner behind the safety filter (brake fallback), against
IDM/MOBIL, on the run's held-out traffic seeds (on test roads for a ``--roads`` run).

    python benchmarks/bench_selection.py --roads ... --out runs/roads.json   # trains, saves the planner
    python benchmarks/bench_planner_closed_loop.py --run runs/roads.json --episodes 50 --workers 2

It drives what ``bench_selection.py --closed-loop`` drives, from the run's saved planner
(``<checkpoints>/planner``: intent predictor, vector scene encoder, the fused scorer,
Platt-scaled gate and τ validation chose) and its memory rebuilt the way the run built it (every
future of its training scenes, keyed by its Stage-1 encoder from ``<checkpoints>/stage1``; the
intent predictor refuses a memory keyed by another encoder), so the closed loop can run apart
from the training, split over processes: ``--workers N`` drives the environments in N
processes. Episodes: ``--episodes`` held-out traffic seeds per environment (the run's
``--test-seeds`` on), each on a test road of its own with ``--roads``; every driver drives the
same episodes; replanning every ``--replan`` s (IDM/MOBIL at the same period and at its native
0.1 s); 95 % intervals over episodes, and per driver the share of plans its fallback decided.
Writes ``results/bench_planner_closed_loop.json`` (and its rows as ``….headline.json``), a
plot of collisions per km and an image strip of one full-planner episode per environment.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from _common import RESULTS, print_table, write_json  # the script folder is on sys.path

SHOWN = ("collisions_per_km", "collided", "offroad_s", "route_completion", "fallback_plans")
#: ``--drivers`` names, each the start of a driver name of :func:`stages.selection.planner_drivers`
DRIVERS = {
    "cv": "constant-velocity retrieval",
    "intent": "intent, K=1",
    "full": "full planner, K=",
    "safety": "full planner + safety filter",
}


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="the JSON a bench_selection.py run wrote (its --out)")
    ap.add_argument("--episodes", type=int, default=50, help="episodes per environment")
    ap.add_argument("--envs", nargs="+", default=None, help="the environments driven (default: every one)")
    ap.add_argument("--drivers", nargs="+", choices=sorted(DRIVERS), default=sorted(DRIVERS))
    ap.add_argument("--replan", type=float, nargs="+", default=[0.1], help="replanning periods (s)")
    ap.add_argument("--duration", type=float, default=20.0, help="episode length (s)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def chosen_drivers(planner: Path, mem: Any, enc: Any, k: int, names: list[str]) -> dict[str, Any]:
    """The drivers ``names`` (:data:`DRIVERS`) of the saved planner."""
    from stages import selection as sel
    from stages.saved_planner import planner_parts

    pred, vec, selection, recipe = planner_parts(planner, enc)
    every = sel.planner_drivers(pred, vec, mem, enc, k, selection, recipe)
    return {n: d for n, d in every.items() if any(DRIVERS[w] in n for w in names)}


def _drive(job: tuple[str, list[str], dict[str, Any], str]) -> tuple[list[dict], dict[str, str]]:
    """One process's share: the environments ``envs`` driven by every chosen driver."""
    import torch
    from stages.saved_planner import memory_of, run_config
    from stages.scenes import closed_loop_episodes
    from stages.sim_planner import drive_all

    run, envs, opts, strips = job
    torch.set_num_threads(1)  # the processes share the cores
    c, planner, k = run_config(run)
    mem, enc = memory_of(c, planner.parent, 1)
    drivers = chosen_drivers(planner, mem, enc, k, opts["drivers"])
    full = next((d for n, d in drivers.items() if n.endswith(f"full planner, K={k}")), None)
    episodes = closed_loop_episodes(envs, opts["episodes"], c.roads, c.test_seeds)
    return drive_all(drivers, episodes, opts["duration"], tuple(opts["replan"]), Path(strips), full)


def main(argv: list[str] | None = None) -> dict:
    from stages.saved_planner import run_config
    from stages.scenes import closed_loop_episodes
    from stages.sim_planner import plot_collisions, with_intervals

    from trajmem_models.sim import ENVS

    a = parse(argv)
    c, planner, k = run_config(a.run)
    envs = sorted(a.envs or ENVS)
    unknown = sorted(set(envs) - set(ENVS))
    if unknown:
        raise SystemExit(f"unknown environments {unknown}; known: {sorted(ENVS)}")
    if a.episodes < 1:
        raise SystemExit(f"--episodes must be at least 1, got {a.episodes}")
    out = Path(a.out) if a.out else RESULTS / "bench_planner_closed_loop.json"
    strips = out.parent / "planner_closed_loop"
    strips.mkdir(parents=True, exist_ok=True)
    opts = {"drivers": a.drivers, "episodes": a.episodes, "duration": a.duration, "replan": a.replan}
    n = max(1, min(a.workers, len(envs)))
    jobs = [(a.run, envs[i::n], opts, str(strips)) for i in range(n)]
    if n == 1:
        parts = [_drive(jobs[0])]
    else:
        with ProcessPoolExecutor(n) as pool:
            parts = list(pool.map(_drive, jobs))
    rows = sorted((r for part, _ in parts for r in part), key=lambda r: (r["env"], r["driver"]))
    strip_paths = {e: p for _, s in parts for e, p in s.items()}
    print_table([with_intervals(r) for r in rows], ["env", "driver", "episodes", *SHOWN])
    plot = plot_collisions(rows, out.with_suffix(".png"))
    payload = {
        "config": vars(a),
        "run_config": vars(c),
        "planner": str(planner),
        "k": k,
        "episodes": closed_loop_episodes(envs, a.episodes, c.roads, c.test_seeds),
        "rows": rows,
        "strips": strip_paths,
        "plot": str(plot) if plot else None,
    }
    path = write_json("bench_planner_closed_loop", payload, str(out))
    headline = {key: payload[key] for key in ("config", "run_config", "k", "rows")}
    write_json(
        "bench_planner_closed_loop.headline", headline, str(path.with_name(path.stem + ".headline.json"))
    )
    return payload


if __name__ == "__main__":
    main()
