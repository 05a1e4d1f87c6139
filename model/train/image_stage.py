"""Stage 1: train the image network with the batch-hard triplet loss (paper Sec. "Image Network", eq. 1).

Batches come from positive pairs with dynamic batch expansion; the whole backbone is fine-tuned; Adam with
LambdaLR factor max(decay ** (epoch // every), 1e-6 / lr) as in the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache
from model.nets.image_network import ImageNetworkConfig, build_image_network
from model.nets.loaders import IMAGE_STAGE
from model.train.augment import ImageAugmentConfig, augment_images
from model.train.losses import batch_hard_triplet_loss
from model.train.runner import OptimizerConfig, StageRun, adam_with_step_decay, fit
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


def train_image(
    run_dir: Path, dataset: PlaceDataset, net_cfg: ImageNetworkConfig, cfg: ImageTrainConfig, seed: int, progress: bool = True
) -> Path:
    run = StageRun(run_dir, IMAGE_STAGE, ["batch_size", "non_zero_share", "lr"])
    if run.finished:
        return run.model_path
    train_idx, _ = train_test_split(dataset)
    sampler = PositivePairBatchSampler(training_positives(dataset, train_idx), cfg.batch, seed=seed, indices=train_idx)
    images = ImageCache(dataset, train_idx, net_cfg.image_width, net_cfg.image_height, progress)
    torch.manual_seed(seed)
    # Channels-last: the CPU convolutions (depthwise ones above all) run faster in it (benchmarks/training.md).
    net = build_image_network(net_cfg).to(memory_format=torch.channels_last)
    optimizer, scheduler = adam_with_step_decay(net.parameters(), cfg)
    epoch_stats = []

    def batches(epoch: int):
        sampler.set_epoch(epoch)
        epoch_stats.clear()
        return list(sampler)

    def step(batch: list[int], rng: torch.Generator):
        x = augment_images(images.batch(batch), cfg.augment, rng).contiguous(memory_format=torch.channels_last)
        positive, negative = batch_masks(dataset, batch)
        _, descriptors = net(x)
        loss, stats = batch_hard_triplet_loss(descriptors, positive, negative, cfg.margin)
        epoch_stats.append(stats)
        row = {"loss": stats.loss, "batch_size": len(batch), "non_zero_share": stats.non_zero_share}
        return (loss if stats.num_non_zero_triplets else None), row

    def restore(state: dict) -> None:
        sampler.batch_size = state["batch_size"]

    steps = fit(
        run, net, optimizer, scheduler, cfg.epochs, batches, step, seed, "stage 1 image", progress,
        end_epoch=lambda rows: sampler.expand(epoch_non_zero_share(epoch_stats)),
        extra_state=lambda: {"batch_size": sampler.batch_size},
        restore=restore,
    )
    run.finish(
        {"state_dict": net.state_dict(), "config": net_cfg.to_dict()},
        {"epochs": cfg.epochs, "steps": steps, "final_batch_size": sampler.batch_size, "train_samples": len(train_idx)},
    )
    return run.model_path
