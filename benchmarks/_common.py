"""Helpers shared by the benchmarks: timing, peak memory, tables and JSON output."""

from __future__ import annotations

import json
import os
import platform
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

from trajmem.index.cpu import features as cpu_features

RESULTS = Path(__file__).resolve().parent / "results"


def median_time(fn: Callable[[], object], repeat: int = 5, warmup: int = 1) -> float:
    """Median wall time (s) of ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def peak_bytes(fn: Callable[[], object]) -> int:
    """Peak bytes allocated through Python and numpy while ``fn`` runs (tracemalloc)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return int(peak)


def provenance() -> dict:
    """What produced a result: the command, ``git describe --always --dirty`` of the checkout and
    the versions of the packages the timings and models depend on."""
    import subprocess
    import sys
    from importlib import metadata

    try:
        describe = (
            subprocess.run(
                ["git", "describe", "--always", "--dirty"],
                cwd=Path(__file__).resolve().parent,
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        describe = None
    versions = {}
    for dist in ("trajmem", "numpy", "torch", "faiss-cpu", "scikit-learn", "h5py", "zarr", "highway-env",
                 "transformers", "shapely", "dask"):  # fmt: skip
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return {"command": [Path(sys.argv[0]).name, *sys.argv[1:]], "git": describe, "versions": versions}


def machine() -> dict:
    try:
        from threadpoolctl import threadpool_info

        blas = [
            {k: i.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
            for i in threadpool_info()
        ]
    except Exception:  # pragma: no cover
        blas = []
    return {
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_features(),  # model, AVX2/AVX-512/AMX flags, bf16 native or emulated
        "python": platform.python_version(),
        "numpy": np.__version__,
        "blas": blas,
    }


def print_table(rows: list[dict], columns: list[str]) -> str:
    """Print and return a GitHub-flavoured markdown table of ``rows``."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |")
    text = "\n".join(lines)
    print(text)
    return text


def write_json(name: str, payload: dict, out: str | None = None) -> Path:
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, "machine": machine(), "provenance": provenance(), **payload}
    path.write_text(json.dumps(payload, indent=2, default=float))
    print(f"wrote {path}")
    return path


def vendor_on_path(vendor: Path) -> None:
    """NAVSIM's and nuPlan-devkit's sources (``../shared/vendor``; not on the registries) on the
    import path, appended so that nothing installed is shadowed (the vendor README's way)."""
    import sys

    for sub in ("navsim", "nuplan-devkit"):
        if (vendor / sub).is_dir() and str(vendor / sub) not in sys.path:
            sys.path.append(str(vendor / sub))
