"""Simulated scenes with scale: highway-env's environments exported as trajmem ``Scene``s
(:mod:`.highway`), written to the cache directory by :func:`generate_scenes` (``trajmem-models
sim``)."""

from __future__ import annotations

from pathlib import Path

from tqdm.auto import tqdm

from trajmem.util import bar_disable

from ..scene.scene import Scene, load_scene, save_scene
from .highway import ENVS, EXPORT_VERSION, SimConfig, config_for, scene_name, simulate_scene, split_of

__all__ = [
    "ENVS",
    "SimConfig",
    "config_for",
    "scene_name",
    "simulate_scene",
    "split_of",
    "split_seeds",
    "generate_scenes",
]


def split_seeds(
    n_train: int,
    n_test: int,
    envs: list[str] | None = None,
    *,
    n_validation: int = 0,
    test_start: int = 1,
) -> dict[tuple[str, str], list[int]]:
    """The first seeds (from 1) of each environment's splits (:func:`split_of`): ``n_train``,
    ``n_test`` and ``n_validation`` scenes in all, shared evenly over ``envs`` (default: every
    environment), rounded up. Returns ``{(env, split): seeds}`` for ``"train"``, ``"test"`` and,
    with ``n_validation > 0``, ``"validation"`` (the three-way split of :func:`split_of`;
    without it the two-way split of earlier runs, whose cached scenes stay valid).
    ``test_start``: the test seeds are the first test seeds ``>= test_start`` — scenes nobody
    looked at while developing, still disjoint from training and validation by construction."""
    from trajmem.errors import ConfigError

    for name, v in (("n_train", n_train), ("n_test", n_test), ("n_validation", n_validation),
                    ("test_start", test_start - 1)):  # fmt: skip
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"{name} must be a non-negative integer (test_start >= 1), got {v!r}")
    envs = sorted(ENVS) if envs is None else list(envs)
    unknown = [e for e in envs if e not in ENVS]
    if unknown or not envs:
        raise ConfigError(f"unknown environments {unknown or envs!r}: use some of {sorted(ENVS)}")
    per_env = {"train": n_train, "test": n_test} | ({"validation": n_validation} if n_validation else {})
    want = {w: -(-n // len(envs)) for w, n in per_env.items()}
    seeds: dict[tuple[str, str], list[int]] = {(env, w): [] for env in envs for w in want}
    for env in envs:
        s = 1
        while any(len(seeds[(env, w)]) < want[w] for w in want):
            w = split_of(s, validation=bool(n_validation))
            if len(seeds[(env, w)]) < want[w] and (w != "test" or s >= test_start):
                seeds[(env, w)].append(s)
            s += 1
    return seeds


def generate_scenes(
    env: str,
    n: int,
    *,
    seed: int = 0,
    out: str | Path | None = None,
    duration_s: float = 20.0,
    progress: bool = True,
    road_seed: int | None = None,
) -> list[Path]:
    """Simulate scenes ``seed .. seed+n-1`` of ``env`` and write each as
    ``<out>/scene-<name>.npz`` (:func:`.highway.scene_name`; default ``out``:
    ``$TRAJMEM_CACHE/sim/<env>``), on the procedural road ``road_seed`` if given (:mod:`.roads`).
    A scene already there of the same duration, road and export version is kept (the export is
    deterministic for its seeds and duration); any other is made again. Returns the paths."""
    from trajmem.cache import cache_dir
    from trajmem.errors import ConfigError

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"the number of scenes must be a positive integer, got {n!r}")
    folder = Path(out) if out is not None else cache_dir("sim", env)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in tqdm(range(seed, seed + n), desc=f"sim {env}", unit="scene", disable=bar_disable(progress)):
        path = folder / f"scene-{scene_name(env, s, road_seed)}.npz"
        meta = _cached_meta(path)
        if (
            meta.get("duration_s") != float(duration_s)
            or meta.get("export_version") != EXPORT_VERSION
            or meta.get("road_seed") != road_seed
        ):
            scene: Scene = simulate_scene(env, s, duration_s=duration_s, road_seed=road_seed)
            save_scene(scene, path)
        paths.append(path)
    return paths


def _cached_meta(path: Path) -> dict:
    """The meta of a cached scene; ``{}`` where there is none or it no longer loads (a file of
    an older export, e.g. with ``ts`` in microseconds): it is made again."""
    from trajmem.errors import TrajmemError

    if not path.exists():
        return {}
    try:
        return load_scene(path).meta or {}
    except TrajmemError:
        return {}
