"""Does the logged driver pass DAC? Per source, the share of scene times at which the logged
future — a good trajectory by construction — is drivable-area compliant as the evaluator scores
it, and where a failure comes from.

    python benchmarks/bench_logged_driver.py                 # 60 scenes per simulated env + nuScenes
    python benchmarks/bench_logged_driver.py --scenes 8      # a quick look
    python benchmarks/bench_logged_driver.py --roads         # and as many on procedural test roads

For every ``--stride``-th eligible time (10 Hz steps) of each scene, the DAC of:

- ``raw``: the logged 10 Hz rear-axle states of the next 4 s, scored without tracking (is the
  logged footprint itself inside the drivable area of the scene's map layers?);
- ``tracked``: the logged future as a proposal (8 poses at 2 Hz), interpolated to 10 Hz and
  tracked by the LQR + bicycle model from the scene's ego state at ``t`` — what
  ``PDMEvaluator`` and ``NavsimScorer`` score as the human (``"_human"``);
- ``tracked, 10 Hz reference``: the logged 10 Hz poses as the reference (no 2 Hz interpolation),
  to separate interpolation from tracking;
- ``tracked, steering 0``: tracked from the ego state with a steering angle of 0, as nuPlan's
  logged states have it (``Scene.ego_states`` carries the steering of the logged yaw rate).

Scenes: the cached simulated scenes of ``benchmarks/bench_sim_planner.py`` (generated when
missing, seeds 1…N of each env) and the shared nuScenes-mini scenes (``../shared/data``, skipped
when absent). Writes ``benchmarks/results/bench_logged_driver.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _common import print_table, write_json  # the script folder is on sys.path

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def logged_dac(scene, t: int) -> dict[str, float]:
    """DAC of the logged future at time index ``t`` three ways (see the module docstring)."""
    from trajmem_models.dynamics.tracker import reference, simulate
    from trajmem_models.labels.pdm import score_states

    human = scene.window(t)[1][None].astype(np.float64)  # (1, 8, 3) rear-axle frame of t
    raw = scene.ego_states[t : t + 41][None]
    tracked = simulate(reference(human), scene.local_state(t))
    logged = scene.rear_axle[t : t + 41]
    heading = np.unwrap(logged[:, 2] - logged[0, 2])
    ref10 = np.concatenate([scene.to_ego(t, logged[:, :2]), heading[:, None]], -1)[None]
    tracked10 = simulate(ref10, scene.local_state(t))
    zero = scene.local_state(t)
    zero[7] = 0.0
    tracked0 = simulate(reference(human), zero)
    out = {}
    variants = (("raw", raw), ("tracked", tracked), ("tracked, 10 Hz reference", tracked10),
                ("tracked, steering 0", tracked0))  # fmt: skip
    for name, st in variants:
        if name != "raw":
            st = st.copy()
            st[..., :3] = scene.to_world(t, st[..., :3])
        out[name] = float(score_states(scene, t, st)["dac"][0])
    return out


def main(argv: list[str] | None = None) -> dict:
    from trajmem_models.labels import load_scene, load_scenes
    from trajmem_models.sim import ENVS, generate_scenes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=60, help="simulated scenes per environment")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--stride", type=int, default=5, help="every STRIDE-th eligible time")
    ap.add_argument("--roads", action="store_true", help="also each env's scenes on test roads of their own")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    sources: dict[str, list] = {}
    for env in sorted(ENVS):
        paths = [
            generate_scenes(env, 1, seed=s, duration_s=a.duration, progress=False)[0]
            for s in range(1, a.scenes + 1)
        ]
        sources[f"highway-env {env}"] = [load_scene(p) for p in paths]
    if a.roads:  # scene i on the i-th test road (procedural roads, trajmem_models.sim.roads)
        from trajmem_models.sim.roads import ROAD_ENVS, road_seeds

        for env in ROAD_ENVS:
            paths = [
                generate_scenes(env, 1, seed=s, duration_s=a.duration, progress=False, road_seed=r)[0]
                for s, r in zip(range(1, a.scenes + 1), road_seeds("test", a.scenes))
            ]
            sources[f"highway-env {env}, new roads"] = [load_scene(p) for p in paths]
    nus = DATA / "scenes_nuscenes_mini"
    if nus.is_dir():
        sources["nuScenes-mini (real)"] = list(load_scenes(nus))
    rows, per_scene = [], {}
    for src, scenes in sources.items():
        got = []
        for sc in scenes:
            for t in sc.eligible_times()[:: a.stride]:
                d = logged_dac(sc, int(t))
                got.append(d)
                if min(d.values()) < 1:
                    per_scene.setdefault(src, {}).setdefault(sc.name, []).append({"t": int(t), **d})
        rows.append(
            {
                "source": src,
                "scenes": len(scenes),
                "scene times": len(got),
                **{f"DAC {k} %": 100 * float(np.mean([g[k] for g in got])) for k in got[0]},
            }
        )
        print(rows[-1], flush=True)
    print_table(rows, list(rows[0]))
    return {
        "rows": rows,
        "failures": per_scene,
        "path": str(
            write_json("bench_logged_driver", {"config": vars(a), "rows": rows, "failures": per_scene}, a.out)
        ),
    }


if __name__ == "__main__":
    main()
