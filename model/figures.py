"""Saving matplotlib figures for every picture of the project (loss curves, recall curves, retrievals).

Figures are drawn on matplotlib's Agg canvas directly (no pyplot): no display, no global figure state, safe to
call from a training loop or a worker thread.
"""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def save_png(fig: Figure, path: Path | str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig).print_png(str(path))
    return path
