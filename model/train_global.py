"""Stage 3: cross-modal global descriptor training (paper Sec. "Cross-Modal Global Descriptor Training", eq. 5).

The whole cloud network (initialised from stage 2, or from scratch for the global-only ablation) learns to give
the frozen image network's descriptor of the same place: GeM over the projected voxels -> Linear -> Smooth L1.
Augmentation: a random rigid transform of the cloud, and image and cloud mirrored together with p = 0.5.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.augment import joint_mirror, random_rigid
from model.cloud_network import CloudNetwork, CloudNetworkConfig
from model.data.format import PlaceDataset
from model.losses import global_loss
from model.place_data import cloud_tensor
from model.run_config import GlobalTrainConfig
from model.train_local import STAGE as LOCAL_STAGE
from model.train_local import cloud_checkpoint, load_cloud_network, teacher_and_images
from model.training import StageRun, adam_with_step_decay, autocast, fit, shuffled_batches

STAGE = "global"


def train_global(
    run_dir: Path, dataset: PlaceDataset, cloud_cfg: CloudNetworkConfig, cfg: GlobalTrainConfig, seed: int, progress: bool = True
) -> Path:
    run = StageRun(run_dir, STAGE, ["lr"])
    if run.finished:
        return run.model_path
    teacher, images, train_idx = teacher_and_images(run_dir, dataset, progress)
    calibration = dataset.header.calibration
    torch.manual_seed(seed)
    if cfg.init == "local":
        net = load_cloud_network(Path(run_dir) / LOCAL_STAGE / "model.pt").train()
    else:
        net = CloudNetwork(calibration, cloud_cfg)
    optimizer, scheduler = adam_with_step_decay(net.parameters(), cfg.lr, cfg.weight_decay, cfg.lr_decay, cfg.lr_decay_every)

    def step(batch: np.ndarray, rng: torch.Generator):
        pairs = []
        for i in batch:
            image, cloud = images.tensor(i), random_rigid(cloud_tensor(dataset, i), cfg.augment, rng)
            if float(torch.rand((), generator=rng)) < cfg.augment.mirror_p:
                image, cloud = joint_mirror(image, cloud)
            pairs.append((image, cloud))
        with torch.no_grad():
            _, target = teacher(torch.stack([image for image, _ in pairs]))
        with autocast(cfg.precision):
            encoded = net.encode([cloud for _, cloud in pairs])
        loss = global_loss(net.describe(net.project(encoded), len(pairs)), target)
        return loss, {"loss": float(loss.detach())}

    steps = fit(
        run, net, optimizer, scheduler, cfg.epochs,
        lambda epoch: shuffled_batches(train_idx, cfg.batch_size, seed, epoch),
        step, seed, "stage 3 global", progress,
    )
    run.finish(
        cloud_checkpoint(net, cloud_cfg, calibration),
        {"epochs": cfg.epochs, "steps": steps, "train_samples": len(train_idx), "init": cfg.init},
    )
    return run.model_path
