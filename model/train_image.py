"""Stage 1: train the image network with the batch-hard triplet loss (paper Sec. "Image Network", eq. 1).

Batches come from positive pairs with dynamic batch expansion; the whole backbone is fine-tuned; Adam with
LambdaLR factor max(decay ** (epoch // every), 1e-6 / lr) as in the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from model.augment import ImageAugmentConfig, augment_image
from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.image_network import ImageNetwork, ImageNetworkConfig, build_image_network
from model.losses import batch_hard_triplet_loss
from model.place_data import ImageCache
from model.sampler import BatchExpansion, PositivePairBatchSampler, batch_masks, epoch_non_zero_share, training_positives
from model.training import StageRun, load_weights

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


def step_decay(lr: float, decay: float, every: int):
    """The reference's LambdaLR factor: decay every `every` epochs, never below an absolute lr of 1e-6."""
    return lambda epoch: max(decay ** (epoch // every), 1e-6 / lr)


def load_image_network(run_dir: Path, cfg: ImageNetworkConfig) -> ImageNetwork:
    """The trained stage-1 network of a run, in eval mode."""
    net = build_image_network(ImageNetworkConfig(**{**cfg.to_dict(), "pretrained": None}))
    net.load_state_dict(load_weights(Path(run_dir) / STAGE / "model.pt")["state_dict"])
    return net.eval()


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
    net = build_image_network(net_cfg)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, step_decay(cfg.lr, cfg.lr_decay, cfg.lr_decay_every))
    start_epoch, step = 0, 0
    state = run.resume()
    if state is not None:
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        sampler.batch_size = state["batch_size"]
        start_epoch, step = state["epoch"], state["step"]

    net.train()
    for epoch in range(start_epoch, cfg.epochs):
        sampler.set_epoch(epoch)
        # Seeded per epoch, so a run resumed from a checkpoint sees the same augmentations as an uninterrupted one.
        augment_rng = torch.Generator().manual_seed(seed * 100_003 + epoch)
        epoch_stats = []
        bar = tqdm(sampler, desc=f"stage 1 image epoch {epoch + 1}/{cfg.epochs}", disable=not progress, leave=False)
        for batch in bar:
            x = torch.stack([augment_image(images.tensor(i), cfg.augment, augment_rng) for i in batch])
            positive, negative = batch_masks(dataset, batch)
            _, descriptors = net(x)
            loss, stats = batch_hard_triplet_loss(descriptors, positive, negative, cfg.margin)
            optimizer.zero_grad(set_to_none=True)
            if stats.num_non_zero_triplets:
                loss.backward()
                optimizer.step()
            epoch_stats.append(stats)
            run.log(
                {
                    "epoch": epoch,
                    "step": step,
                    "loss": stats.loss,
                    "batch_size": len(batch),
                    "non_zero_share": stats.non_zero_share,
                    "lr": optimizer.param_groups[0]["lr"],
                }
            )
            step += 1
            bar.set_postfix(loss=f"{stats.loss:.3f}", batch=len(batch))
        sampler.expand(epoch_non_zero_share(epoch_stats))
        scheduler.step()
        run.checkpoint(
            {
                "model": net.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "batch_size": sampler.batch_size,
                "epoch": epoch + 1,
                "step": step,
            }
        )
    run.finish(
        {"state_dict": net.state_dict(), "config": net_cfg.to_dict()},
        {"epochs": cfg.epochs, "steps": step, "final_batch_size": sampler.batch_size, "train_samples": len(train_idx)},
    )
    return run.model_path
