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
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from common.fsio import FolderInUse, FolderLock, atomic_file, remove_temporaries
from model.errors import VxpError
from model.nets.loaders import CHECKPOINT_NAME
from model.train.loss_curve import plot_loss_curve

PRECISIONS = ("fp32", "bf16", "fp16")
LOW_PRECISION = {"bf16": torch.bfloat16, "fp16": torch.float16}


def check_precision(precision: str, section: str) -> None:
    if precision not in PRECISIONS:
        raise VxpError(f"{section}.precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")


def autocast(precision: str, device: torch.device | str = "cpu") -> torch.autocast:
    """The context a stage runs its network's forward in (stages 2 and 3: the cloud encoder, VFE and sparse
    convolutions; the projection, GeM, head and losses run after it in fp32, and the backward outside it, as AMP
    does).

    "bf16" / "fp16": autocast to bfloat16 / float16 on the device, so the GEMMs run in low precision (on CPUs only
    those with AMX / AVX512-BF16 run bf16 natively; fp16 trains with a gradient scaler, `fit`). `vxp bench
    training` measures speed and distance from fp32 (benchmarks/training.md); the presets keep fp32.
    """
    device_type = torch.device(device).type
    if precision == "bf16" and device_type == "cpu" and not torch.cpu._is_avx512_bf16_supported():
        warn_once("bf16 autocast on a CPU without native bf16 (AVX512-BF16/AMX) is emulated and slower than fp32;"
                  " use precision fp32")
    if precision == "fp16" and device_type == "cpu":
        warn_once("fp16 autocast on a CPU is emulated and slower than fp32; use precision fp32 (or fp16 on CUDA)")
    return torch.autocast(device_type, dtype=LOW_PRECISION.get(precision, torch.bfloat16), enabled=precision != "fp32")


def gradient_scaler(precision: str, device: torch.device | str) -> torch.amp.GradScaler:
    """fp16 scales the loss, as AMP does (fp16 gradients underflow otherwise); fp32 and bf16 pass through it."""
    return torch.amp.GradScaler(torch.device(device).type, enabled=precision == "fp16")


def optimizer_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, scaler: torch.amp.GradScaler) -> None:
    """Back-propagate the (scaled) loss and take the optimiser's step; gradients must have been zeroed."""
    scaler.scale(loss).backward()
    scaler.step(optimizer)
    scaler.update()


def use_sparse_backend(backend: str, device: torch.device | str) -> None:
    """spconv's CPU kernels are only right on one thread (model/nets/spconv_backend.py): a CPU stage that trains
    with it runs on one."""
    if backend == "spconv" and torch.device(device).type == "cpu" and torch.get_num_threads() != 1:
        warn_once("sparse_backend spconv on the CPU: training on one thread (its CPU kernels race on several)")
        torch.set_num_threads(1)


_WARNED: set[str] = set()


def warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        tqdm.write(f"warning: {message}")


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def on_cpu(obj: Any) -> Any:
    """The same nested dicts and lists with every tensor copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


def atomic_torch_save(obj: Any, path: Path) -> None:
    """A crash leaves the old checkpoint or the new, never half of one (common/fsio.py's atomic_file)."""
    with atomic_file(Path(path)) as fh:
        torch.save(obj, fh)


def lock_run(run_dir: Path) -> FolderLock:
    """Hold a run folder for one training process: two would append to the same loss CSVs and overwrite each
    other's checkpoints. Use as `with lock_run(run): ...`; the lock goes when the process does."""
    try:
        return FolderLock(Path(run_dir))
    except FolderInUse as err:
        raise VxpError(f"{run_dir}: in use by another training process (pid {err.holder});"
                       " wait for it to finish or train in another run folder") from None


@dataclass(frozen=True)
class OptimizerConfig:
    """Every stage's schedule and optimiser; each stage's config extends it (defaults: stage 2's,
    docs/reference.md#optimisers)."""

    epochs: int = 30
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95  # the learning rate is multiplied by this every `lr_decay_every` epochs
    lr_decay_every: int = 2


def adam_with_step_decay(params, cfg: OptimizerConfig) -> tuple[torch.optim.Adam, torch.optim.lr_scheduler.LambdaLR]:
    """The optimiser of every stage (docs/reference.md#optimisers): Adam, and `step_decay`."""
    optimizer = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return optimizer, step_decay(optimizer, cfg)


def step_decay(optimizer: torch.optim.Optimizer, cfg: OptimizerConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR factor lr_decay ** (epoch // lr_decay_every) that never takes a parameter group's learning rate
    below 1e-6."""
    def factor(lr: float, epoch: int) -> float:
        return max(cfg.lr_decay ** (epoch // cfg.lr_decay_every), 1e-6 / lr)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, [partial(factor, g["lr"]) for g in optimizer.param_groups])


def shuffled_batches(indices: np.ndarray, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """One epoch of batches over `indices`, in an order fixed by (seed, epoch) so a resumed run repeats it."""
    order = np.random.default_rng([seed, epoch]).permutation(np.asarray(indices))
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


class StageRun:
    """One stage's folder: appends loss rows, saves and restores checkpoints."""

    def __init__(self, run_dir: Path, stage: str, columns: list[str], device: torch.device | str = "cpu",
                 model_path: Path | None = None):
        """model_path: where the trained weights go, if not the stage folder's model.pt (a stage that trains the
        networks of other stages' checkpoints, as LIP-Loc's does)."""
        self.dir = Path(run_dir) / stage
        self.device = str(device)  # recorded in each checkpoint and the summary: a run may resume on another
        self.dir.mkdir(parents=True, exist_ok=True)
        remove_temporaries(self.dir)  # what a writer killed mid-checkpoint left (lock_run keeps live writers out)
        self.stage = stage
        self.columns = ["epoch", "step", "loss", *columns]
        self.csv_path = self.dir / "losses.csv"
        self.last_path = self.dir / "last.pt"
        self.model_path = self.dir / CHECKPOINT_NAME if model_path is None else Path(model_path)
        self.started = time.time()
        self.elapsed_before = 0.0

    @property
    def finished(self) -> bool:
        return self.model_path.is_file()

    @property
    def resumable(self) -> bool:
        """A checkpoint exists, so `fit` will restore the model from it."""
        return self.last_path.is_file()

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
        atomic_torch_save({**state, "elapsed_s": self.elapsed(), "device": self.device}, self.last_path)

    def finish(self, weights: dict[str, Any], summary: dict[str, Any], also: dict[Path, dict[str, Any]] | None = None,
               ) -> None:
        """Save the trained weights (and `also`, path -> weights of more networks, first: the stage is finished
        once model_path exists), the loss curve and the summary."""
        for path, more in (also or {}).items():
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            atomic_torch_save(on_cpu(more), Path(path))
        self.model_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_torch_save(on_cpu(weights), self.model_path)  # trained weights load anywhere, GPU or not
        if self.csv_path.exists():
            plot_loss_curve(self.csv_path, self.dir / "loss_curve.png")
        summary = {"stage": self.stage, "device": self.device, "wall_time_s": round(self.elapsed(), 1), **summary}
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))


def fit(
    run: StageRun,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    epochs: int,
    batches: Callable[[int], Iterable[Any]],
    step: Callable[[Any], tuple[torch.Tensor | None, dict[str, Any]]],
    desc: str,
    progress: bool = True,
    end_epoch: Callable[[list[dict[str, Any]]], None] | None = None,
    extra_state: Callable[[], dict[str, Any]] | None = None,
    restore: Callable[[dict[str, Any]], None] | None = None,
    precision: str = "fp32",
) -> int:
    """The epoch loop every stage shares; returns the number of optimiser steps.

    batches(epoch) gives the epoch's batches (prepared ahead by model/data/pipeline.py, each with its own random
    generator); step(batch) returns (loss to back-propagate or None to skip the update, row for losses.csv with at
    least "loss"). The state is checkpointed after each epoch (with `extra_state()`), so a resumed run repeats an
    uninterrupted one. The checkpoint's tensors load onto whichever device the model is on now. fp16 scales the
    loss (`gradient_scaler`). A ReduceLROnPlateau scheduler steps on the epoch's mean training loss.
    """
    start_epoch, steps = 0, 0
    scaler = gradient_scaler(precision, run.device)
    state = run.resume()
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])  # moves the optimiser state to the parameters' device
        scheduler.load_state_dict(state["scheduler"])
        if state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        if restore is not None:
            restore(state)
        start_epoch, steps = state["epoch"], state["step"]
    model.train()
    for epoch in range(start_epoch, epochs):
        rows = []
        bar = tqdm(batches(epoch), desc=f"{desc} epoch {epoch + 1}/{epochs}", disable=not progress, leave=False)
        for batch in bar:
            loss, row = step(batch)
            optimizer.zero_grad(set_to_none=True)
            if loss is not None:
                optimizer_step(optimizer, loss, scaler)
            row = {"epoch": epoch, "step": steps, **row, "lr": optimizer.param_groups[0]["lr"]}
            run.log(row)
            rows.append(row)
            steps += 1
            bar.set_postfix({k: (f"{v:.3f}" if isinstance(v, float) else v) for k, v in row.items()
                             if k not in ("epoch", "step", "lr")})
        if end_epoch is not None:
            end_epoch(rows)
        if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
            scheduler.step(float(np.mean([row["loss"] for row in rows])))
        else:
            scheduler.step()
        run.checkpoint(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": epoch + 1,
                "step": steps,
                "scaler": scaler.state_dict(),
                **(extra_state() if extra_state is not None else {}),
            }
        )
    return steps
