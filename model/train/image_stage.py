"""Stage 1: train the image network with the batch-hard triplet loss (paper Sec. "Image Network", eq. 1).

Batches come from positive pairs with dynamic batch expansion; the whole backbone is fine-tuned; Adam with
LambdaLR factor max(decay ** (epoch // every), 1e-6 / lr) (docs/reference.md#optimisers).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import torch

from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache
from model.data.pipeline import batch_generator, prepared
from model.nets.image_network import ImageNetwork, ImageNetworkConfig, build_image_network
from model.nets.loaders import IMAGE_STAGE, image_checkpoint
from model.train.augment import ImageAugmentConfig, augment_images
from model.train.losses import TripletStats, batch_hard_triplet_loss
from model.train.runner import OptimizerConfig, StageRun, adam_with_step_decay, autocast, check_precision, fit
from model.train.sampler import (
    BatchExpansion,
    PositivePairBatchSampler,
    batch_masks,
    epoch_non_zero_share,
    training_positives,
)


@dataclass(frozen=True)
class ImageTrainConfig(OptimizerConfig):
    epochs: int = 100
    lr: float = 1e-5
    margin: float = 0.3
    batch: BatchExpansion = field(default_factory=BatchExpansion)
    augment: ImageAugmentConfig = field(default_factory=ImageAugmentConfig)
    precision: str = "fp32"  # autocast of the image network's forward: fp32 | bf16 | fp16 (model/train/runner.py)

    def __post_init__(self) -> None:
        check_precision(self.precision, "train_image")


def prepare_image_batch(
    dataset: PlaceDataset, images: ImageCache, augment: ImageAugmentConfig, rng: torch.Generator, batch: list[int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """In the input pipeline, on the CPU: the augmented images and the batch's positive and negative masks."""
    return (augment_images(images.batch(batch), augment, rng), *batch_masks(dataset, batch))


def image_forward(
    net: ImageNetwork, batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor], margin: float, precision: str,
    device: torch.device | str,
) -> tuple[torch.Tensor, torch.Tensor, TripletStats]:
    """A prepared batch on the device: the image network (channels-last) under autocast, the batch-hard triplet
    loss; returns the descriptors, the loss and its statistics."""
    x, positive, negative = (t.to(device, non_blocking=True) for t in batch)
    with autocast(precision, device):
        _, descriptors = net(x.contiguous(memory_format=torch.channels_last))
    descriptors = descriptors.float()
    loss, stats = batch_hard_triplet_loss(descriptors, positive, negative, margin)
    return descriptors, loss, stats


def train_image(
    run_dir: Path, dataset: PlaceDataset, net_cfg: ImageNetworkConfig, cfg: ImageTrainConfig, seed: int,
    progress: bool = True, device: torch.device | str = "cpu", workers: int = 0,
) -> Path:
    run = StageRun(run_dir, IMAGE_STAGE, ["batch_size", "non_zero_share", "lr"], device)
    if run.finished:
        return run.model_path
    train_idx, _ = train_test_split(dataset)
    sampler = PositivePairBatchSampler(training_positives(dataset, train_idx), cfg.batch, seed=seed, indices=train_idx)
    images = ImageCache(dataset, train_idx, net_cfg.image_width, net_cfg.image_height, progress)
    torch.manual_seed(seed)
    # Channels-last: the CPU convolutions (depthwise ones above all) run faster in it (benchmarks/training.md).
    net = build_image_network(net_cfg).to(device, memory_format=torch.channels_last)
    optimizer, scheduler = adam_with_step_decay(net.parameters(), cfg)
    epoch_stats = []

    def load(epoch: int, position: int, batch: list[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return prepare_image_batch(dataset, images, cfg.augment, batch_generator(seed, epoch, position), batch)

    def batches(epoch: int):
        sampler.set_epoch(epoch)
        epoch_stats.clear()
        return prepared(list(sampler), partial(load, epoch), workers, device)

    def step(batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor]):
        _, loss, stats = image_forward(net, batch, cfg.margin, cfg.precision, device)
        epoch_stats.append(stats)
        row = {"loss": stats.loss, "batch_size": len(batch[0]), "non_zero_share": stats.non_zero_share}
        return (loss if stats.num_non_zero_triplets else None), row

    def restore(state: dict) -> None:
        sampler.batch_size = state["batch_size"]

    steps = fit(
        run, net, optimizer, scheduler, cfg.epochs, batches, step, "stage 1 image", progress,
        end_epoch=lambda rows: sampler.expand(epoch_non_zero_share(epoch_stats)),
        extra_state=lambda: {"batch_size": sampler.batch_size},
        restore=restore, precision=cfg.precision,
    )
    run.finish(
        image_checkpoint(net, net_cfg),
        {"epochs": cfg.epochs, "steps": steps, "final_batch_size": sampler.batch_size, "train_samples": len(train_idx)},
    )
    return run.model_path
