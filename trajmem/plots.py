"""Matplotlib figures (written to files; the Agg backend, no display needed)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    from ._optional import require

    matplotlib = require("matplotlib", "plots", "drawing a plot")
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_min_ade_vs_k(
    curves: Mapping[str, tuple[Sequence[int], Sequence[float]]], path: str | Path, title: str = ""
) -> Path:
    """minADE@K (m) against K (log axis), one line per producer."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, (ks, vals) in curves.items():
        ax.plot(ks, vals, marker="o", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("K (candidates retrieved)")
    ax.set_ylabel("minADE@K (m)")
    ax.set_title(title or "What the top-K can reach")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_candidates_bev(
    candidates: np.ndarray,
    ground_truth: np.ndarray,
    path: str | Path,
    *,
    chosen: np.ndarray | None = None,
    history: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Bird's-eye view of one scene: ``candidates (K, T, 3)`` (grey, best rank darkest), the
    ground truth ``(T, 3)``, an optional chosen trajectory and the ego history. x forward is
    drawn upward, y left to the left, as drivers see it."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 6))
    k = len(candidates)
    for i in range(k - 1, -1, -1):
        c = candidates[i]
        shade = 0.35 + 0.6 * i / max(k - 1, 1)
        ax.plot(-c[:, 1], c[:, 0], color=str(shade), lw=0.8, zorder=1)
    gt = np.concatenate([np.zeros((1, 3)), ground_truth])
    ax.plot(-gt[:, 1], gt[:, 0], color="tab:green", lw=2.2, label="ground truth", zorder=3)
    if chosen is not None:
        ch = np.concatenate([np.zeros((1, 3)), chosen])
        ax.plot(-ch[:, 1], ch[:, 0], color="tab:red", lw=1.8, ls="--", label="chosen", zorder=4)
    if history is not None:
        ax.plot(-history[:, 1], history[:, 0], color="tab:blue", lw=1.5, label="history", zorder=2)
    ax.scatter([0], [0], marker="^", color="black", zorder=5, label="ego")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("−y (m): the ego's left is drawn on the left")
    ax.set_ylabel("x forward (m)")
    ax.set_title(title or f"top-{k} candidates")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_coverage_vs_size(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    radius: float = 1.0,
    title: str = "",
) -> Path:
    """Coverage at ``radius`` (share of held-out queries) against memory size (log axis), one
    line or point set per kind of memory."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, (sizes, cov) in series.items():
        ax.plot(sizes, cov, marker="o", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("memory size (trajectories)")
    ax.set_ylabel(f"coverage @ {radius:g} m ADE")
    ax.set_ylim(0, 1.02)
    ax.set_title(title or "Which memory covers held-out driving")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
