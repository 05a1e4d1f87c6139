"""The training loss curve each stage draws beside its losses.csv."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from model.errors import VxpError
from model.figures import save_png


def smooth(values: np.ndarray, weight: float = 0.9) -> np.ndarray:
    """Exponential moving average, debiased at the start (TensorBoard's smoothing)."""
    if not 0.0 <= weight < 1.0:
        raise ValueError(f"smoothing weight must lie in [0, 1), got {weight}")
    out, acc = np.empty(len(values)), 0.0
    for t, v in enumerate(values):
        acc = weight * acc + (1.0 - weight) * v
        out[t] = acc / (1.0 - weight ** (t + 1))
    return out


def _read_rows(source: Path | str | Sequence[Mapping[str, Any]]) -> tuple[str, list[Mapping[str, Any]]]:
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise VxpError(f"{path}: loss CSV not found")
        with path.open(newline="", encoding="utf-8") as fh:
            return str(path), list(csv.DictReader(fh))
    return "loss rows", list(source)


def plot_loss_curve(
    source: Path | str | Sequence[Mapping[str, Any]],
    path: Path | str,
    step_key: str = "step",
    loss_key: str = "loss",
    title: str = "Training loss",
    smoothing: float = 0.9,
) -> Path:
    """Loss per step from a training CSV (or its rows as dicts), raw and smoothed."""
    where, rows = _read_rows(source)
    if not rows:
        raise VxpError(f"{where}: no loss rows to plot")
    missing = [k for k in (step_key, loss_key) if k not in rows[0]]
    if missing:
        raise VxpError(f"{where}: missing column(s) {', '.join(missing)}; found {', '.join(map(str, rows[0]))}")
    try:
        steps = np.array([float(r[step_key]) for r in rows])
        loss = np.array([float(r[loss_key]) for r in rows])
    except (TypeError, ValueError) as err:
        raise VxpError(f"{where}: non-numeric {step_key!r} or {loss_key!r} value: {err}") from None
    fig = Figure(figsize=(7, 4))
    ax = fig.add_subplot()
    ax.plot(steps, loss, color="#1f77b4", alpha=0.3, linewidth=1, label="per step")
    finite = np.isfinite(loss)
    smoothed = smooth(loss[finite], smoothing)
    ax.plot(steps[finite], smoothed, color="#1f77b4", linewidth=2, label=f"smoothed (EMA {smoothing})")
    ax.set(title=title, xlabel=step_key, ylabel=loss_key)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    return save_png(fig, path)
