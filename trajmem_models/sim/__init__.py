"""Simulated scenes with scale: highway-env's environments exported as trajmem ``Scene``s
(:mod:`.highway`), written to the cache directory by :func:`generate_scenes` (``trajmem-models
sim``)."""

from __future__ import annotations

from pathlib import Path

from tqdm.auto import tqdm

from trajmem._progress import bar_disable

from ..labels.scene import Scene, load_scene, save_scene
from .highway import ENVS, SimConfig, config_for, simulate_scene, split_of

__all__ = ["ENVS", "SimConfig", "config_for", "simulate_scene", "split_of", "generate_scenes"]


def generate_scenes(
    env: str,
    n: int,
    *,
    seed: int = 0,
    out: str | Path | None = None,
    duration_s: float = 20.0,
    progress: bool = True,
) -> list[Path]:
    """Simulate scenes ``seed .. seed+n-1`` of ``env`` and write each as
    ``<out>/scene-<env>-<seed>.npz`` (default ``out``: ``$TRAJMEM_CACHE/sim/<env>``). A scene
    already there of the same duration is kept (the export is deterministic for its seed and
    duration); one of another duration is made again. Returns the paths."""
    from trajmem.cache import cache_dir
    from trajmem.errors import ConfigError

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"the number of scenes must be a positive integer, got {n!r}")
    folder = Path(out) if out is not None else cache_dir("sim", env)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in tqdm(range(seed, seed + n), desc=f"sim {env}", unit="scene", disable=bar_disable(progress)):
        path = folder / f"scene-{env}-{s:06d}.npz"
        if not path.exists() or (load_scene(path).meta or {}).get("duration_s") != float(duration_s):
            scene: Scene = simulate_scene(env, s, duration_s=duration_s)
            save_scene(scene, path)
        paths.append(path)
    return paths
