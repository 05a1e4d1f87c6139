"""Stage 1: train the image network with the batch-hard triplet loss (paper Sec. "Image Network", eq. 1).

Batches come from positive pairs with dynamic batch expansion; the whole backbone is fine-tuned; Adam with
LambdaLR factor max(decay ** (epoch // every), 1e-6 / lr) as in the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from model.augment import ImageAugmentConfig, augment_images
from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.image_network import ImageNetwork, ImageNetworkConfig, build_image_network
from model.losses import batch_hard_triplet_loss
from model.place_data import ImageCache
from model.sampler import BatchExpansion, PositivePairBatchSampler, batch_masks, epoch_non_zero_share, training_positives
from model.training import StageRun, adam_with_step_decay, fit, load_weights

STAGE = "image"


@dataclass(frozen=True)
class ImageTrainConfig:
    epochs: int = 100
    lr: float = 1e-5
    weight_decay: float = 1e-6
    lr_decay: float = 0.95
    lr_decay_every: int = 2
    margin: float = 0.3
    batch: BatchExpansion = field(default_factory=BatchExpansion)
    augment: ImageAugmentConfig = field(default_factory=ImageAugmentConfig)


def load_image_network(run_dir: Path) -> tuple[ImageNetwork, ImageNetworkConfig]:
    """The trained stage-1 network of a run folder, frozen (eval mode, no gradients), and its config."""
    saved = load_weights(Path(run_dir) / STAGE / "model.pt")
    cfg = ImageNetworkConfig(**{**saved["config"], "pretrained": None})  # the weights come from the checkpoint
    net = build_image_network(cfg)
    net.load_state_dict(saved["state_dict"])
    net.requires_grad_(False)
    return net.eval(), cfg


def train_image(
    run_dir: Path, dataset: PlaceDataset, net_cfg: ImageNetworkConfig, cfg: ImageTrainConfig, seed: int, progress: bool = True
) -> Path:
    run = StageRun(run_dir, STAGE, ["batch_size", "non_zero_share", "lr"])
    if run.finished:
        return run.model_path
    train_idx, _ = train_test_split(dataset)
    sampler = PositivePairBatchSampler(training_positives(dataset, train_idx), cfg.batch, seed=seed, indices=train_idx)
    images = ImageCache(dataset, train_idx, net_cfg.image_width, net_cfg.image_height, progress)
    torch.manual_seed(seed)
    # Channels-last: the CPU convolutions (depthwise ones above all) run ~1.6x faster in it (benchmarks/training.md).
    net = build_image_network(net_cfg).to(memory_format=torch.channels_last)
    optimizer, scheduler = adam_with_step_decay(net.parameters(), cfg.lr, cfg.weight_decay, cfg.lr_decay, cfg.lr_decay_every)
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
