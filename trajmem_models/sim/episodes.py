"""Closed-loop episodes summarised with 95 % intervals (bootstrap over episodes, seed 42).

Per driver and environment: collisions per km (a ratio of sums: collisions over km driven),
the share of episodes that collided, off-road seconds per episode, progress (m) per episode,
the share of plans whose tracked execution is uncomfortable, completion (the share of the
planned duration driven before a collision), where highway-env plans a route, route
completion, and for a retrieval planner the share of its plans that its fallback decided.
Every figure is an :class:`~trajmem_models.protocol.Interval`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from trajmem.errors import ConfigError

from ..protocol import Interval, bootstrap_interval, ratio_interval

#: The per-episode figures summarised as a mean over episodes (the Episode attribute of each).
MEANS = {
    "collided": "collisions",
    "offroad_s": "offroad_s",
    "progress_m": "distance_m",
    "uncomfortable_plans": "uncomfortable_plans",
    "completion": "completed",
}


def summarize(episodes: Sequence[Any], *, n_boot: int = 1000, seed: int = 42) -> dict[str, Interval | None]:
    """``{figure: Interval}`` of ``episodes`` (:class:`~.closed_loop.Episode`, one driver and
    environment): ``collisions_per_km`` and :data:`MEANS`; ``route_completion`` over the
    episodes that had a route and ``fallback_plans`` (the share of an episode's plans that the
    fallback decided) over those whose driver reported its plans (each ``None`` where none
    had)."""
    if not len(episodes):
        raise ConfigError("summarize needs at least one episode")
    units = np.arange(len(episodes))
    out: dict[str, Interval | None] = {
        "collisions_per_km": ratio_interval(
            [e.collisions for e in episodes],
            [e.distance_m / 1000.0 for e in episodes],
            n_boot=n_boot,
            seed=seed,
        )
    }
    for figure, attr in MEANS.items():
        out[figure] = bootstrap_interval(
            [float(getattr(e, attr)) for e in episodes], units, n_boot=n_boot, seed=seed
        )
    for figure in ("route_completion", "fallback_plans"):
        have = [float(v) for e in episodes if (v := getattr(e, figure, None)) is not None]
        out[figure] = (
            bootstrap_interval(have, np.arange(len(have)), n_boot=n_boot, seed=seed) if have else None
        )
    return out
