"""The steps of a run that `vxp train` and the benchmark drivers share: reuse another run's trained image network,
and train (or resume, or skip when finished) one stage of the run's method."""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from model.data.format import PlaceDataset
from model.errors import VxpError
from model.nets.loaders import CHECKPOINT_NAME, IMAGE_STAGE
from model.train.global_stage import train_global
from model.train.image_stage import train_image
from model.train.liploc_stage import train_liploc
from model.train.local_stage import train_local
from model.train.run_config import RunConfig, read_run_config


def image_source(source: Path, cfg: RunConfig) -> Path:
    """The finished image stage of run `source`, checked to match `cfg`'s image network and dataset."""
    source_cfg = read_run_config(source)
    if source_cfg.image != cfg.image or source_cfg.dataset != cfg.dataset:
        raise VxpError(f"--image-from {source}: its image network or dataset differs from this run's config")
    src = Path(source) / IMAGE_STAGE
    if not (src / CHECKPOINT_NAME).is_file():
        raise VxpError(f"--image-from {source}: its image stage has not finished")
    return src


def reuse_image_network(run_dir: Path, source: Path, cfg: RunConfig) -> None:
    """Copy the finished image stage of the run `source` into `run_dir` (once), when its image network and dataset
    are this run's config's (image_source)."""
    src, dst = image_source(source, cfg), Path(run_dir) / IMAGE_STAGE
    if not (dst / CHECKPOINT_NAME).is_file():
        shutil.copytree(src, dst, dirs_exist_ok=True)


def train_stage(
    run_dir: Path, dataset: PlaceDataset, cfg: RunConfig, stage: str, progress: bool = True,
    device: torch.device | str = "cpu", workers: int = 0,
) -> Path:
    """Train (or resume, or skip when finished) one stage of a run on a device, its batches prepared by `workers`
    input-pipeline processes; returns its model.pt."""
    cfg.check_stage(stage, run_dir)
    if stage == "image":
        return train_image(run_dir, dataset, cfg.image, cfg.train_image, cfg.seed, progress, device, workers)
    if stage == "local":
        return train_local(run_dir, dataset, cfg.cloud, cfg.train_local, cfg.seed, progress, device, workers)
    if stage == "liploc":
        return train_liploc(run_dir, dataset, cfg.image, cfg.liploc, cfg.train_liploc, cfg.seed, progress, device,
                            workers)
    return train_global(run_dir, dataset, cfg.cloud_network, cfg.train_global, cfg.seed, progress, device, workers)
