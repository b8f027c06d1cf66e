"""An evaluation protocol that cannot be tuned on the test set: statistics over scenes and the
folds of cross-fitting.

- :func:`scene_means` averages per-scene-time values to one value per scene (the unit that is
  resampled: scene times of one scene are not independent).
- :func:`bootstrap_interval` is the 95 % interval of a mean over scenes; :func:`paired_difference`
  the interval of a *difference* of two methods on the same scenes (each resample draws scenes
  once and takes both methods' values of them), which is much narrower than two overlapping
  intervals suggest.
- :func:`ratio_interval` is the interval of a rate, a ratio of sums over units (collisions per
  km over closed-loop episodes).
- :func:`cross_fit_folds` splits training scenes into folds so that the candidate pools of a fold
  come from a model trained without it (:func:`out_of_fold`).
- :func:`choose_on_validation` picks a setting (a K, a threshold, fusion weights) by a score
  computed on validation scenes only, and records the grid so the choice can be checked.

Seeds default to 42 so every interval repeats.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from trajmem.errors import ConfigError, ShapeError

T = TypeVar("T", bound=Hashable)


def _values(values: Any, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or not len(v):
        raise ShapeError(
            f"{name} must be a non-empty 1-D array of per-scene-time values, got shape {v.shape}"
        )
    if not np.isfinite(v).all():
        raise ConfigError(f"{name} holds {int((~np.isfinite(v)).sum())} non-finite value(s)")
    return v


def scene_means(values: Any, scenes: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(names (S,), means (S,))``: the mean of ``values (N,)`` over the scene times of each
    scene named in ``scenes (N,)``, names sorted."""
    v = _values(values, "values")
    s = np.asarray(scenes)
    if s.shape != v.shape:
        raise ShapeError(f"scenes must name every value: {s.shape} names for {v.shape} values")
    names, inv = np.unique(s, return_inverse=True)
    sums = np.bincount(inv, weights=v, minlength=len(names))
    return names, sums / np.bincount(inv, minlength=len(names))


def _resample(n: int, n_boot: int, seed: int) -> np.ndarray:
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 100:
        raise ConfigError(f"n_boot must be an integer >= 100, got {n_boot!r}")
    return np.random.default_rng(seed).integers(0, n, (n_boot, n))


@dataclass(frozen=True)
class Interval:
    """A mean over scenes with its 95 % bootstrap interval (``lo``, ``hi``) and the number of
    scenes; for a paired difference also the share of resamples at or below 0."""

    mean: float
    lo: float
    hi: float
    scenes: int
    p_le_0: float | None = None

    def __str__(self) -> str:
        return f"{self.mean:+.2f} [{self.lo:+.2f}, {self.hi:+.2f}]"

    def as_dict(self) -> dict[str, float | int | None]:
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi, "scenes": self.scenes, "p_le_0": self.p_le_0}


def bootstrap_interval(values: Any, scenes: Any, *, n_boot: int = 1000, seed: int = 42) -> Interval:
    """The mean of the per-scene means of ``values`` and its 95 % percentile interval,
    resampling scenes with replacement."""
    _, m = scene_means(values, scenes)
    means = m[_resample(len(m), n_boot, seed)].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return Interval(float(m.mean()), float(lo), float(hi), len(m))


def paired_difference(a: Any, b: Any, scenes: Any, *, n_boot: int = 1000, seed: int = 42) -> Interval:
    """``mean(a − b)`` over scenes and its paired 95 % interval: ``a`` and ``b`` are two
    methods' values at the same scene times ``(N,)`` (same order), ``scenes (N,)`` their scenes;
    every resample draws scenes and keeps both methods' values of each drawn scene together."""
    av, bv = _values(a, "a"), _values(b, "b")
    if av.shape != bv.shape:
        raise ShapeError(f"a and b must hold the same scene times: shapes {av.shape} and {bv.shape}")
    _, d = scene_means(av - bv, scenes)
    means = d[_resample(len(d), n_boot, seed)].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return Interval(float(d.mean()), float(lo), float(hi), len(d), float((means <= 0).mean()))


def ratio_interval(numerator: Any, denominator: Any, *, n_boot: int = 1000, seed: int = 42) -> Interval:
    """``sum(numerator) / sum(denominator)`` over units ``(N,)`` (episodes: collisions over km
    driven) and its 95 % percentile interval, resampling units with replacement (a rate is a
    ratio of sums, not a mean of per-unit rates: a short episode with one collision would
    otherwise count as a huge rate). ``denominator`` must be positive in sum."""
    num, den = _values(numerator, "numerator"), _values(denominator, "denominator")
    if num.shape != den.shape:
        raise ShapeError(f"numerator and denominator must hold the same units: {num.shape} and {den.shape}")
    if (den < 0).any() or den.sum() <= 0:
        raise ConfigError(f"the denominators must be >= 0 with a positive sum, got sum {den.sum()!r}")
    idx = _resample(len(num), n_boot, seed)
    dens = den[idx].sum(1)
    ratios = num[idx].sum(1) / np.where(dens > 0, dens, np.nan)
    lo, hi = np.nanpercentile(ratios, [2.5, 97.5])
    return Interval(float(num.sum() / den.sum()), float(lo), float(hi), len(num))


def cross_fit_folds(names: Sequence[T], n_folds: int, *, seed: int = 42) -> dict[T, int]:
    """A fold (``0 … n_folds − 1``) for each distinct name (a scene), shuffled with ``seed`` and
    dealt round robin, so folds differ in size by at most one scene."""
    if isinstance(n_folds, bool) or not isinstance(n_folds, int) or n_folds < 2:
        raise ConfigError(f"n_folds must be an integer >= 2, got {n_folds!r}")
    uniq = list(dict.fromkeys(names))
    if len(uniq) < n_folds:
        raise ConfigError(f"{len(uniq)} distinct scenes cannot fill {n_folds} folds")
    order = np.random.default_rng(seed).permutation(len(uniq))
    return {uniq[i]: int(j % n_folds) for j, i in enumerate(order)}


def out_of_fold(folds: dict[T, int], fold: int) -> list[T]:
    """The names a fold's model trains on: every name not in ``fold``."""
    if fold not in set(folds.values()):
        raise ConfigError(f"fold {fold!r} is not one of {sorted(set(folds.values()))}")
    return [n for n, f in folds.items() if f != fold]


@dataclass(frozen=True)
class Choice:
    """The setting chosen on validation, its score and the whole grid (setting, score)."""

    setting: Any
    score: float
    grid: list[tuple[Any, float]]


def choose_on_validation(settings: Iterable[Any], score: Callable[[Any], float]) -> Choice:
    """The setting with the highest ``score(setting)`` — a function that must only look at
    validation scenes; ties go to the earlier setting (list the simpler or default one first)."""
    grid = []
    for s in settings:
        v = float(score(s))
        if not np.isfinite(v):
            raise ConfigError(f"the validation score of {s!r} is {v}")
        grid.append((s, v))
    if not grid:
        raise ConfigError("no settings to choose from")
    best = max(range(len(grid)), key=lambda i: (grid[i][1], -i))
    return Choice(grid[best][0], grid[best][1], grid)


def cross_fit(
    names: Sequence[T],
    folds: dict[T, int],
    fit: Callable[[list[T]], Any],
    apply: Callable[[Any, T], Any],
) -> dict[T, Any]:
    """``{name: apply(model_f, name)}`` where ``model_f = fit(out_of_fold(folds, f))`` for the fold
    ``f`` of each name: every output comes from a model that never trained on its own name (the
    scorer's candidate pools from an intent predictor that did not see their scene)."""
    missing = [n for n in names if n not in folds]
    if missing:
        raise ConfigError(f"{missing[:3]} has no fold (folds cover {len(folds)} names)")
    out: dict[T, Any] = {}
    for f in sorted(set(folds.values())):
        here = [n for n in names if folds[n] == f]
        if not here:
            continue
        model = fit(out_of_fold(folds, f))
        for n in here:
            out[n] = apply(model, n)
    return out
