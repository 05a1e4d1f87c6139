"""A contact sheet of any place dataset: the trajectory map with runs and test regions, and a few samples per
condition with the LiDAR points projected onto the image (coloured by depth) through the header's calibration,
so a person sees at a glance what a converter or the synthetic town made and whether the calibration fits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from model.data.format import PlaceDataset, load_cloud, load_image
from model.data.subsample import evenly

MAX_DEPTH_M = 40.0


def pick_samples(dataset: PlaceDataset, per_condition: int) -> dict[str, list[int]]:
    """Up to `per_condition` sample indices per condition label, evenly spread over the dataset."""
    by_condition: dict[str, list[int]] = {}
    for i, s in enumerate(dataset.samples):
        by_condition.setdefault(s.condition or "-", []).append(i)
    picks = {}
    for condition in sorted(by_condition):
        idx = by_condition[condition]
        picks[condition] = [idx[j] for j in evenly(len(idx), per_condition)]
    return picks


def _draw_map(ax, dataset: PlaceDataset) -> None:
    colours = [f"C{i % 10}" for i in range(len(dataset.runs))]
    for run, colour in zip(dataset.runs, colours):
        xy = dataset.positions(dataset.run_indices(run))
        ax.plot(xy[:, 1], xy[:, 0], ".-", ms=2, lw=0.6, color=colour, label=run)
    for region in dataset.header.test_regions:
        ax.add_patch(
            Rectangle(
                (region.easting_min, region.northing_min),
                region.easting_max - region.easting_min,
                region.northing_max - region.northing_min,
                fill=False,
                ec="red",
                lw=1.2,
            )
        )
        ax.text(region.easting_min, region.northing_max, region.name, color="red", fontsize=7, va="bottom")
    ax.set_aspect("equal")
    ax.set_xlabel("easting [m]")
    ax.set_ylabel("northing [m]")
    ax.set_title(
        f"{dataset.header.name}: {len(dataset)} samples, {len(dataset.runs)} runs (red: test regions)", fontsize=9
    )
    ax.legend(fontsize=6, loc="upper right", ncols=max(1, len(dataset.runs) // 8))


def _draw_sample(ax, dataset: PlaceDataset, index: int) -> None:
    sample = dataset.samples[index]
    image = load_image(sample.image)
    height, width = image.shape[:2]
    uv, depth, inside = dataset.header.calibration.project(load_cloud(sample.cloud), width, height)
    ax.imshow(image)
    order = np.argsort(-depth[inside])  # near points drawn last, on top
    size = float(np.clip(3000.0 / max(int(inside.sum()), 1), 0.3, 2.0))  # dense scans get finer dots
    ax.scatter(
        uv[inside][order, 0],
        uv[inside][order, 1],
        c=depth[inside][order],
        cmap="turbo",
        vmin=0,
        vmax=MAX_DEPTH_M,
        s=size,
        linewidths=0,
        alpha=0.8,
    )
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_axis_off()
    ax.set_title(f"{sample.id} [{sample.condition or '-'}] {int(inside.sum())} pts", fontsize=7)


def write_contact_sheet(dataset: PlaceDataset, path: Path, samples_per_condition: int = 3) -> Path:
    """Draw the sheet and save it as PNG at `path`; returns the path."""
    picks = pick_samples(dataset, samples_per_condition)
    rows = max(1, len(picks))
    cols = max(1, max((len(v) for v in picks.values()), default=1))
    fig = Figure(figsize=(6 + 3.2 * cols, max(6.0, 2.6 * rows)), dpi=110)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(rows, cols + 2)
    _draw_map(fig.add_subplot(grid[:, :2]), dataset)
    for r, indices in enumerate(picks.values()):
        for c, index in enumerate(indices):
            _draw_sample(fig.add_subplot(grid[r, c + 2]), dataset, index)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", metadata={"Software": None})
    return path
