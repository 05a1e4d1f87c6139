"""Pictures of evaluation results: Recall@K curves and retrieved places on the trajectory (model/figures.py draws)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from model.errors import VxpError
from model.eval.recall import PairRecall, RunSamples
from model.figures import save_png

HIT, MISS = "#2ca02c", "#d62728"


def _draw_recall_curves(
    ax: Any, results: Mapping[str, Sequence[float]], title: str, colors: Mapping[str, str] | None = None
) -> None:
    if not results:
        raise VxpError("no recall curves to plot: the results are empty")
    for label, curve in results.items():
        y = np.asarray(curve, dtype=np.float64)
        if y.ndim != 1 or len(y) == 0:
            raise VxpError(f"recall curve {label!r} must be a non-empty list of Recall@K values, got shape {y.shape}")
        color = None if colors is None else colors.get(label)
        ax.plot(np.arange(1, len(y) + 1), y, marker="o", markersize=3, label=label, color=color)
    ax.set(title=title, xlabel="K (top-K retrieved)", ylabel="Recall@K (%)", ylim=(0, 100))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")


def plot_recall_curves(results: Mapping[str, Sequence[float]], path: Path | str, title: str = "Recall@K") -> Path:
    """One line per method or mode: label -> [Recall@1, Recall@2, ...] in percent (e.g. MeanRecall.recall_at)."""
    fig = Figure(figsize=(6, 4.5))
    _draw_recall_curves(fig.add_subplot(), results, title)
    return save_png(fig, path)


def plot_recall_panels(
    panels: Mapping[str, Mapping[str, Sequence[float]]], path: Path | str, title: str,
    colors: Mapping[str, str] | None = None,
) -> Path:
    """One panel per mode, one line per method in each: panel title -> label -> Recall@K curve (the paper's
    Recall@N figures, methods compared within a retrieval mode); `colors` keeps a method's colour across panels."""
    if not panels:
        raise VxpError("no recall panels to plot: the results are empty")
    columns = min(2, len(panels))
    rows = -(-len(panels) // columns)
    fig = Figure(figsize=(6 * columns, 4.5 * rows))
    for i, (panel, results) in enumerate(panels.items()):
        _draw_recall_curves(fig.add_subplot(rows, columns, i + 1), results, panel, colors)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


def plot_retrievals_on_trajectory(
    database_xy: np.ndarray,
    query_xy: np.ndarray,
    hit_at_1: np.ndarray,
    path: Path | str,
    retrieved_xy: np.ndarray | None = None,
    title: str = "Retrieved places (R@1)",
) -> Path:
    """The database trajectory, each query coloured by hit/miss at R@1 and, when given, a line to the place it
    retrieved first. Positions are (northing, easting); the map shows easting right and northing up."""
    database_xy, query_xy = np.asarray(database_xy, float).reshape(-1, 2), np.asarray(query_xy, float).reshape(-1, 2)
    hit = np.asarray(hit_at_1, dtype=bool)
    if len(query_xy) == 0 or len(database_xy) == 0:
        raise VxpError("nothing to draw: no queries or an empty database trajectory")
    if len(hit) != len(query_xy) or (retrieved_xy is not None and len(retrieved_xy) != len(query_xy)):
        raise VxpError(f"{len(query_xy)} queries but {len(hit)} hit flags / retrieved places")
    fig = Figure(figsize=(6, 6))
    ax = fig.add_subplot()
    ax.plot(database_xy[:, 1], database_xy[:, 0], "-", color="0.6", linewidth=1, zorder=1)
    ax.scatter(database_xy[:, 1], database_xy[:, 0], s=4, color="0.6", label="database", zorder=1)
    if retrieved_xy is not None:
        retrieved_xy = np.asarray(retrieved_xy, float).reshape(-1, 2)
        for q, r, h in zip(query_xy, retrieved_xy, hit):
            ax.plot([q[1], r[1]], [q[0], r[0]], color=HIT if h else MISS, linewidth=0.6, alpha=0.6, zorder=2)
    for flag, colour, name in ((True, HIT, "hit"), (False, MISS, "miss")):
        sel = hit == flag
        label = f"query {name} ({sel.sum()})"
        ax.scatter(query_xy[sel, 1], query_xy[sel, 0], s=16, color=colour, label=label, zorder=3)
    share = 100.0 * hit.mean()
    ax.set(title=f"{title}: {share:.1f}% of {len(hit)}", xlabel="easting (m)", ylabel="northing (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    return save_png(fig, path)


def plot_pair_on_trajectory(pair: PairRecall, runs: Mapping[str, RunSamples], path: Path | str) -> Path:
    """`plot_retrievals_on_trajectory` for one evaluated run pair of `metrics.evaluate_run_pairs`."""
    r = pair.recall
    if r.num_evaluated == 0:
        raise VxpError(f"run pair {pair.query_run} -> {pair.database_run} has no evaluated query to draw")
    db = runs[pair.database_run].positions
    return plot_retrievals_on_trajectory(
        db,
        runs[pair.query_run].positions[r.query_rows],
        r.hit_at_1,
        path,
        retrieved_xy=db[r.top1],
        title=f"{pair.query_run} ({pair.query_condition}) -> {pair.database_run} ({pair.database_condition})",
    )
