"""What the commands share: one-line errors, reports, the Dask client, encoders of memories."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np

from ..data import read_scenes, write_trajectory_set
from ..encoders import by_name
from ..errors import ConfigError


def emit(args: Any, report: dict[str, Any], text: str) -> int:
    """Print ``report`` as JSON with ``--json``, else ``text``; exit code 0."""
    print(json.dumps(report, indent=2, default=float) if args.json else text)
    return 0


def transform_set(args: Any, work: Callable[[np.ndarray], tuple[np.ndarray, dict, dict, str]]) -> int:
    """The read → transform → write → report skeleton of the trajectory-set commands: read
    ``args.input`` (``args.split``), ``work(trajectories)`` returns the trajectories to write,
    their provenance columns, the report and its text; written atomically to ``args.output``."""
    traj = read_scenes(args.input, args.split).future
    out, provenance, report, text = work(traj)
    write_trajectory_set(args.output, out, **provenance)
    return emit(args, {"input": len(traj), **report, "output": args.output}, f"{text} -> {args.output}")


def memory_encoder(memory: Any, override: str | None) -> Any:
    """The encoder of ``memory`` (rebuilt from its header), or ``override`` by name."""
    from ..encoders import from_config

    if override:
        return by_name(override)
    return from_config(memory.encoder_config or {})


def dask_client(address: str) -> Any:
    """A ``dask.distributed.Client`` for a scheduler address, or ``local:N`` for a LocalCluster
    of N worker processes on this machine."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--dask needs the 'dask' extra: pip install trajmem[dask]") from None
    if address.startswith("local:"):
        text = address.split(":", 1)[1] or "2"
        if not text.isdigit() or int(text) < 1:
            raise ConfigError(f"--dask local:N needs a positive number of workers N, got {address!r}")
        n = int(text)
        return Client(
            LocalCluster(n_workers=n, threads_per_worker=1, dashboard_address=None, silence_logs=40)
        )
    return Client(address)
