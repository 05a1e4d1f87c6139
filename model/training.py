"""What the three training stages share: the run folder, per-step loss CSV, checkpoints and resuming.

A run folder holds the resolved config (config.yaml) and one sub-folder per stage:

    RUN/config.yaml
    RUN/<stage>/last.pt         everything needed to resume (model, optimiser, scheduler, epoch, stage state)
    RUN/<stage>/model.pt        the trained weights once the stage has finished
    RUN/<stage>/losses.csv      one row per optimiser step
    RUN/<stage>/loss_curve.png
    RUN/<stage>/summary.json    wall time, epochs, final loss
"""

from __future__ import annotations

import csv
import json
import os
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.errors import VxpError


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def atomic_torch_save(obj: Any, path: Path) -> None:
    """Write to a temporary file, fsync, rename: a crash leaves the old checkpoint or the new, never half of one."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_weights(path: Path) -> dict[str, Any]:
    if not Path(path).is_file():
        raise VxpError(f"{path}: no trained weights here (did the previous stage finish?)")
    return torch.load(path, map_location="cpu", weights_only=False)


class StageRun:
    """One stage's folder: appends loss rows, saves and restores checkpoints."""

    def __init__(self, run_dir: Path, stage: str, columns: list[str]):
        self.dir = Path(run_dir) / stage
        self.dir.mkdir(parents=True, exist_ok=True)
        self.stage = stage
        self.columns = ["epoch", "step", "loss", *columns]
        self.csv_path = self.dir / "losses.csv"
        self.last_path = self.dir / "last.pt"
        self.model_path = self.dir / "model.pt"
        self.started = time.time()
        self.elapsed_before = 0.0

    @property
    def finished(self) -> bool:
        return self.model_path.is_file()

    def resume(self) -> dict[str, Any] | None:
        """The last checkpoint's state, or None for a fresh start; the loss CSV is cut back to that checkpoint."""
        if not self.last_path.is_file():
            if self.csv_path.exists():
                self.csv_path.unlink()
            return None
        state = torch.load(self.last_path, map_location="cpu", weights_only=False)
        self.elapsed_before = float(state.get("elapsed_s", 0.0))
        if self.csv_path.exists():
            with self.csv_path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r["step"]) < state["step"]]
            self._write_rows(rows)
        return state

    def _write_rows(self, rows: list[dict[str, Any]]) -> None:
        with self.csv_path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.columns)
            writer.writeheader()
            writer.writerows(rows)

    def log(self, row: dict[str, Any]) -> None:
        new = not self.csv_path.exists()
        with self.csv_path.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.columns)
            if new:
                writer.writeheader()
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})

    def elapsed(self) -> float:
        return self.elapsed_before + time.time() - self.started

    def checkpoint(self, state: dict[str, Any]) -> None:
        atomic_torch_save({**state, "elapsed_s": self.elapsed()}, self.last_path)

    def finish(self, weights: dict[str, Any], summary: dict[str, Any]) -> None:
        from model.plots import plot_loss_curve

        atomic_torch_save(weights, self.model_path)
        if self.csv_path.exists():
            plot_loss_curve(self.csv_path, self.dir / "loss_curve.png")
        summary = {"stage": self.stage, "wall_time_s": round(self.elapsed(), 1), **summary}
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))
