"""Figures of candidate sets and memories, on matplotlib's object API: no backend is chosen or
switched (a notebook's stays as it is), every function draws into ``ax=`` when given (else a new
figure) and returns the ``Figure``; ``path=`` saves it too. The ``plots`` extra."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _axes(ax: Any, size: tuple[float, float]) -> tuple[Any, Any]:
    """``(figure, axes)``: the given axes' figure, or a new figure of ``size`` inches."""
    from ._optional import require

    require("matplotlib", "plots", "drawing a plot")
    if ax is not None:
        return ax.figure, ax
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    return fig, fig.add_subplot()


def _finish(fig: Any, path: str | Path | None) -> Any:
    if path is not None:
        fig.tight_layout()
        fig.savefig(Path(path), dpi=120)
    return fig


def plot_min_ade_vs_k(
    curves: Mapping[str, tuple[Sequence[int], Sequence[float]]],
    path: str | Path | None = None,
    title: str = "",
    *,
    ax: Any = None,
) -> Any:
    """minADE@K (m) against K (log axis), one line per producer. Returns the Figure."""
    fig, ax = _axes(ax, (5.5, 4))
    for name, (ks, vals) in curves.items():
        ax.plot(ks, vals, marker="o", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("K (candidates retrieved)")
    ax.set_ylabel("minADE@K (m)")
    ax.set_title(title or "What the top-K can reach")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)  # the curves fall from the left
    return _finish(fig, path)


def plot_candidates_bev(
    candidates: np.ndarray,
    ground_truth: np.ndarray,
    path: str | Path | None = None,
    *,
    chosen: np.ndarray | None = None,
    history: np.ndarray | None = None,
    title: str = "",
    k_searched: int | None = None,
    ax: Any = None,
    legend: bool = True,
) -> Any:
    """Bird's-eye view of one scene in the ego frame (x forward along the horizontal axis, y left
    upward; values as they are): ``candidates (K, T, 3)`` (grey, best rank darkest), the ground
    truth ``(T, 3)``, an optional chosen trajectory and the ego history. The title names the K
    searched (``k_searched``, default the candidates drawn); the legend sits below the axes
    (``legend=False``: none, e.g. for one shared legend of several panels, :func:`plot_bev_panels`).
    Returns the Figure."""
    fig, ax = _axes(ax, (6.0, 5.0))
    k = len(candidates)
    for i in range(k - 1, -1, -1):
        c = candidates[i]
        shade = 0.35 + 0.6 * i / max(k - 1, 1)
        ax.plot(c[:, 0], c[:, 1], color=str(shade), lw=0.8, zorder=1)
    ax.plot([], [], color="0.5", lw=0.8, label=f"candidates (top {k}, darker = better ranked)")
    gt = np.concatenate([np.zeros((1, 3)), ground_truth])
    ax.plot(gt[:, 0], gt[:, 1], color="tab:green", lw=2.2, label="ground truth", zorder=3)
    if chosen is not None:
        ch = np.concatenate([np.zeros((1, 3)), chosen])
        ax.plot(ch[:, 0], ch[:, 1], color="tab:red", lw=1.8, ls="--", label="chosen", zorder=4)
    if history is not None:
        ax.plot(history[:, 0], history[:, 1], color="tab:blue", lw=1.5, label="history", zorder=2)
    ax.scatter([0], [0], marker=">", color="black", zorder=5, label="ego (rear axle)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.set_title(title or f"top-{k_searched or k} candidates", fontsize=10)
    if legend:  # below the axes: never on the ego, never taking the width
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=8, frameon=False)
    ax.grid(True, alpha=0.3)
    return _finish(fig, path)


def plot_bev_panels(
    panels: Sequence[Mapping[str, Any]],
    path: str | Path | None = None,
    *,
    title: str = "",
) -> Any:
    """Several :func:`plot_candidates_bev` views side by side with one legend below them, e.g.
    the oracle and a constant-velocity query of the same scene. Each panel is the keyword
    arguments of :func:`plot_candidates_bev` (``candidates``, ``ground_truth``, ``title`` …).
    Returns the Figure."""
    from ._optional import require

    require("matplotlib", "plots", "drawing a plot")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0 * len(panels), 5.0), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, panel in zip(axes, panels):
        plot_candidates_bev(**panel, ax=ax, legend=False)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="outside lower center", ncol=min(len(labels), 5), fontsize=8, frameon=False
    )
    if title:
        fig.suptitle(title, fontsize=11)
    if path is not None:
        fig.savefig(Path(path), dpi=120)
    return fig


def plot_coverage_vs_size(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path | None = None,
    *,
    radius: float = 1.0,
    title: str = "",
    ax: Any = None,
) -> Any:
    """Coverage at ``radius`` (share of held-out queries) against memory size (log axis), one
    line or point set per kind of memory. Returns the Figure."""
    fig, ax = _axes(ax, (7.0, 4))
    for name, (sizes, cov) in series.items():
        ax.plot(sizes, cov, marker="o", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("memory size (trajectories)")
    ax.set_ylabel(f"coverage @ {radius:g} m ADE")
    ax.set_ylim(0, 1.02)
    ax.set_title(title or "Which memory covers held-out driving")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)  # off the curves
    return _finish(fig, path)
