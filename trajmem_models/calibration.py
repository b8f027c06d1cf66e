"""Calibrated failure probabilities for a gate: what a probability of 0.2 should mean.

A gate trained with a positive weight ``w`` in its BCE (the paper's 8) predicts odds inflated
``w``-fold: :func:`unweight` undoes exactly that prior shift. :class:`PlattScaling` fits a
logistic map of the logit on validation scenes (scikit-learn's ``LogisticRegression``, as
Platt's method is usually run); :func:`expected_calibration_error` and :func:`reliability`
(scikit-learn's ``calibration_curve``) measure the result, and :func:`plot_reliability` draws it.
Everything here is numpy and scikit-learn (the ``reduced`` extra): no torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajmem.errors import ConfigError, ShapeError


def _probabilities(p: object, name: str = "probabilities") -> np.ndarray:
    arr = np.asarray(p, np.float64)
    if not np.isfinite(arr).all() or (arr < 0).any() or (arr > 1).any():
        raise ConfigError(f"{name} must be finite probabilities in [0, 1]")
    return arr


def _labels(y: object, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(y)
    if arr.shape != shape:
        raise ShapeError(f"labels must have the shape of the probabilities {shape}, got {arr.shape}")
    if not np.isin(arr, (0, 1)).all():
        raise ConfigError("labels must be 0 (passes) or 1 (fails)")
    return arr.astype(bool)


def unweight(p: object, pos_weight: float) -> np.ndarray:
    """Probabilities of a model trained with BCE ``pos_weight`` on the positives, with the
    ``pos_weight``-fold inflation of their odds removed: ``p / (p + w · (1 − p))``."""
    if isinstance(pos_weight, bool) or not isinstance(pos_weight, (int, float)) or not pos_weight > 0:
        raise ConfigError(f"pos_weight must be a positive number, got {pos_weight!r}")
    q = _probabilities(p)
    return q / (q + float(pos_weight) * (1.0 - q))


@dataclass(frozen=True)
class PlattScaling:
    """``σ(a · logit(p) + b)`` fitted on validation (``a``, ``b`` as fitted)."""

    a: float
    b: float

    @classmethod
    def fit(cls, probabilities: object, labels: object, *, eps: float = 1e-6) -> PlattScaling:
        """Fit on validation ``probabilities`` and their 0/1 ``labels`` (any shape, flattened)."""
        from sklearn.linear_model import LogisticRegression

        p = _probabilities(probabilities)
        y = _labels(labels, p.shape).reshape(-1)
        if y.all() or not y.any():
            raise ConfigError("calibration needs both passing and failing candidates among the labels")
        x = _logit(p.reshape(-1), eps)[:, None]
        lr = LogisticRegression(C=1e6, max_iter=1000).fit(x, y)  # (almost) unregularised: Platt's
        return cls(a=float(lr.coef_[0, 0]), b=float(lr.intercept_[0]))

    def __call__(self, probabilities: object, *, eps: float = 1e-6) -> np.ndarray:
        p = _probabilities(probabilities)
        z = self.a * _logit(p, eps) + self.b
        return 1.0 / (1.0 + np.exp(-z))

    def as_dict(self) -> dict[str, float]:
        return {"a": self.a, "b": self.b}


def _logit(p: np.ndarray, eps: float) -> np.ndarray:
    q = np.clip(p, eps, 1 - eps)
    return np.log(q) - np.log1p(-q)


def expected_calibration_error(probabilities: object, labels: object, *, bins: int = 15) -> float:
    """The expected calibration error over ``bins`` equal-width probability bins: the mean over
    candidates of ``|positive rate − mean probability|`` of their bin."""
    p = _probabilities(probabilities).reshape(-1)
    y = _labels(labels, np.shape(probabilities)).reshape(-1)  # type: ignore[call-overload]
    if len(p) == 0:
        raise ConfigError("no probabilities to calibrate")
    which = np.minimum((p * bins).astype(np.int64), bins - 1)
    err = 0.0
    for b in range(bins):
        sel = which == b
        if sel.any():
            err += sel.sum() * abs(y[sel].mean() - p[sel].mean())
    return float(err / len(p))


def reliability(probabilities: object, labels: object, *, bins: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """``(observed positive rate, mean predicted probability)`` per non-empty bin
    (scikit-learn's ``calibration_curve``)."""
    from sklearn.calibration import calibration_curve

    p = _probabilities(probabilities).reshape(-1)
    y = _labels(labels, np.shape(probabilities)).reshape(-1)  # type: ignore[call-overload]
    return calibration_curve(y, p, n_bins=bins, strategy="uniform")


def plot_reliability(
    curves: dict[str, tuple[object, object]],
    path: str | Path | None = None,
    *,
    bins: int = 15,
    ax: Any = None,
) -> Any:
    """A reliability diagram, one line per ``name: (probabilities, labels)`` with its ECE in the
    legend; returns the Figure (saved to ``path`` when given)."""
    from trajmem.util import require_extras

    require_extras("a reliability diagram", "plots")
    if ax is None:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(4.5, 4.5), layout="constrained")
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfectly calibrated")
    for name, (p, y) in curves.items():
        obs, pred = reliability(p, y, bins=bins)
        ece = expected_calibration_error(p, y, bins=bins)
        ax.plot(pred, obs, marker="o", label=f"{name} (ECE {ece:.3f})")
    ax.set_xlabel("predicted failure probability")
    ax.set_ylabel("observed failure rate")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, alpha=0.3)
    if path is not None:
        fig.savefig(Path(path), dpi=120)
    return fig
