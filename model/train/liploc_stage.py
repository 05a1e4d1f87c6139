"""LIP-Loc's training (Shubodh et al., 2024), the baseline's one stage: the image encoder and the range-image
encoder trained together with the CLIP loss (model/train/losses.py clip_loss) on batches of image-scan pairs of
the training split. Only the pair of one timestamp is a positive: two samples of one place from different runs
are each other's negatives, as in LIP-Loc (docs/reference.md#lip-loc; what the VXP paper holds responsible for
LIP-Loc's sensitivity to the sampling of the data). Both encoders start from their backbone's pretrained weights.

When done, the image encoder is written where stage 1's checkpoint lies and the LiDAR encoder where stage 3's
does (model/nets/loaders.py), so that evaluation and export read a LIP-Loc run as any other; RUN/liploc/ holds
the stage's losses, checkpoints and summary.

The recipe of the authors' public code is a choice of the config (model/train/run_config.py LipLocTrainConfig):
random cut-outs of both inputs, AdamW with a learning rate per module (`liploc_optimizer`) and a plateau schedule;
the other choice is Adam with the step decay of VXP's stages. The losses.csv `lr` column is the first parameter
group's: the camera backbone's under AdamW.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache, cloud_tensor
from model.data.pipeline import batch_generator, prepared
from model.nets.image_network import ImageNetworkConfig, build_image_network
from model.nets.liploc_network import RangeImageNetwork, RangeImageNetworkConfig, build_range_image_network
from model.nets.loaders import GLOBAL_STAGE, IMAGE_STAGE, checkpoint_path, cloud_checkpoint, image_checkpoint
from model.train.augment import CutoutConfig, random_cutout
from model.train.losses import clip_loss
from model.train.run_config import LipLocTrainConfig
from model.train.runner import StageRun, autocast, fit, shuffled_batches, step_decay

LIPLOC_STAGE = "liploc"


def prepare_liploc_batch(
    dataset: PlaceDataset, images: ImageCache, lidar: RangeImageNetwork, cutout: CutoutConfig, rng: torch.Generator,
    batch: np.ndarray,
) -> tuple[torch.Tensor, torch.Tensor]:
    """In the input pipeline, on the CPU: the batch's images and its scans' range images, each with its cut-outs
    (drawn independently for the two)."""
    range_images = lidar.images([cloud_tensor(dataset, i) for i in batch])
    return random_cutout(images.batch(batch), cutout, rng), random_cutout(range_images, cutout, rng)


def liploc_parameter_groups(encoders: nn.ModuleDict, cfg: LipLocTrainConfig) -> list[dict]:
    """AdamW's groups: the camera backbone at lr_image_encoder, the LiDAR backbone at lr_cloud_encoder, every other
    trainable parameter (the projection heads, and GeM's exponent where there is one) at lr_heads."""
    backbones = {"image": encoders["image"].backbone, "lidar": encoders["lidar"].encoder.backbone}
    taken = {id(p) for net in backbones.values() for p in net.parameters()}
    groups = [(backbones["image"].parameters(), cfg.lr_image_encoder),
              (backbones["lidar"].parameters(), cfg.lr_cloud_encoder),
              ((p for p in encoders.parameters() if id(p) not in taken), cfg.lr_heads)]
    return [{"params": [p for p in params if p.requires_grad], "lr": lr, "weight_decay": cfg.weight_decay}
            for params, lr in groups]


def liploc_optimizer(
    encoders: nn.ModuleDict, cfg: LipLocTrainConfig
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """The stage's optimiser and schedule, as the config picks them (LipLocTrainConfig)."""
    if cfg.optimizer == "adam":
        optimizer = torch.optim.Adam(encoders.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        optimizer = torch.optim.AdamW(liploc_parameter_groups(encoders, cfg))
    if cfg.schedule == "plateau":
        return optimizer, torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, factor=cfg.plateau_factor, patience=cfg.plateau_patience)
    return optimizer, step_decay(optimizer, cfg)


def liploc_forward(
    encoders: nn.ModuleDict, batch: tuple[torch.Tensor, torch.Tensor], temperature: float, precision: str,
    device: torch.device | str,
) -> torch.Tensor:
    """A prepared batch on the device: both encoders' raw embeddings under autocast, the CLIP loss."""
    image_batch, range_batch = (t.to(device, non_blocking=True) for t in batch)
    with autocast(precision, device):
        _, image_embeddings = encoders["image"].embed(image_batch)
        cloud_embeddings = encoders["lidar"].embed(range_batch)
    return clip_loss(image_embeddings.float(), cloud_embeddings.float(), temperature)


def train_liploc(
    run_dir: Path, dataset: PlaceDataset, image_cfg: ImageNetworkConfig, lidar_cfg: RangeImageNetworkConfig,
    cfg: LipLocTrainConfig, seed: int, progress: bool = True, device: torch.device | str = "cpu", workers: int = 0,
) -> Path:
    run = StageRun(run_dir, LIPLOC_STAGE, ["lr"], device, model_path=checkpoint_path(run_dir, GLOBAL_STAGE))
    if run.finished:
        return run.model_path
    train_idx, _ = train_test_split(dataset)
    images = ImageCache(dataset, train_idx, image_cfg.image_width, image_cfg.image_height, progress)
    torch.manual_seed(seed)
    encoders = nn.ModuleDict({"image": build_image_network(image_cfg), "lidar": build_range_image_network(lidar_cfg)})
    encoders.to(device)
    optimizer, scheduler = liploc_optimizer(encoders, cfg)

    def load(epoch: int, position: int, batch: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        rng = batch_generator(seed, epoch, position)
        return prepare_liploc_batch(dataset, images, encoders["lidar"], cfg.cutout, rng, batch)

    def step(batch: tuple[torch.Tensor, torch.Tensor]):
        loss = liploc_forward(encoders, batch, cfg.temperature, cfg.precision, device)
        return loss, {"loss": float(loss.detach())}

    steps = fit(
        run, encoders, optimizer, scheduler, cfg.epochs,
        lambda epoch: prepared(shuffled_batches(train_idx, cfg.batch_size, seed, epoch), partial(load, epoch), workers,
                               device),
        step, "LIP-Loc", progress, precision=cfg.precision,
    )
    run.finish(
        cloud_checkpoint(encoders["lidar"], lidar_cfg, dataset.header.calibration),
        {"epochs": cfg.epochs, "steps": steps, "train_samples": len(train_idx)},
        also={checkpoint_path(run_dir, IMAGE_STAGE): image_checkpoint(encoders["image"], image_cfg)},
    )
    return run.model_path
