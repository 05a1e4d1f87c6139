"""Stage 2: cross-modal local feature training (paper Sec. "Cross-modal Local Feature Training", eq. 4).

The frozen stage-1 image network gives the local feature map M_I of each image; the voxel branch's output V_out,
projected through the camera (Voxel-Pixel projection) onto the same h x w grid, must regress M_I at every
projected voxel (inverse-depth-weighted Smooth L1).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import torch

from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache, cloud_tensor
from model.data.pipeline import batch_generator, prepared
from model.nets.cloud_network import CloudNetwork, CloudNetworkConfig
from model.nets.image_network import ImageNetwork
from model.nets.loaders import LOCAL_STAGE, cloud_checkpoint, load_image_network
from model.nets.projection import PixelFeatures
from model.nets.sparse_conv import SparseTensor
from model.train.augment import ScanAugmentConfig, augment_scan
from model.train.losses import local_loss
from model.train.run_config import LocalTrainConfig
from model.train.runner import StageRun, adam_with_step_decay, autocast, fit, shuffled_batches, use_sparse_backend


def teacher_and_images(
    run_dir: Path, dataset: PlaceDataset, progress: bool, device: torch.device | str = "cpu"
) -> tuple[ImageNetwork, ImageCache, np.ndarray]:
    """What stages 2 and 3 share: the frozen stage-1 network (on the device), the training split and its images
    at that network's resolution."""
    teacher, image_cfg = load_image_network(run_dir)
    teacher.to(device)
    train_idx, _ = train_test_split(dataset)
    return teacher, ImageCache(dataset, train_idx, image_cfg.image_width, image_cfg.image_height, progress), train_idx


def encode_prepared(
    net: CloudNetwork, voxelized: tuple[torch.Tensor, ...], size: int, precision: str, device: torch.device | str
) -> SparseTensor:
    """V_out of clouds the input pipeline voxelised (CloudNetwork.voxelize): moved to the device, the encoder under
    autocast. Stages 2 and 3 both encode this way."""
    with autocast(precision, device):
        return net.encode_voxels(*(t.to(device, non_blocking=True) for t in voxelized), size)


def prepare_local_batch(
    dataset: PlaceDataset, images: ImageCache, net: CloudNetwork, augment: ScanAugmentConfig, rng: torch.Generator,
    batch: np.ndarray,
) -> tuple[torch.Tensor, tuple[torch.Tensor, ...], int]:
    """In the input pipeline, on the CPU: the batch's images and its voxelised, augmented clouds."""
    clouds = [augment_scan(cloud_tensor(dataset, i), augment, rng) for i in batch]
    return images.batch(batch), net.voxelize(clouds), len(batch)


def local_forward(
    net: CloudNetwork, teacher: ImageNetwork, batch: tuple[torch.Tensor, tuple[torch.Tensor, ...], int],
    precision: str, device: torch.device | str,
) -> tuple[PixelFeatures, torch.Tensor]:
    """A prepared batch on the device: the teacher's local map, the projected voxel features, the local loss."""
    image_batch, voxelized, size = batch
    with torch.no_grad():
        image_map, _ = teacher(image_batch.to(device, non_blocking=True))
    projected = net.project(encode_prepared(net, voxelized, size, precision, device))
    return projected, local_loss(projected.features, image_map, projected.batch, projected.v, projected.u,
                                 projected.depth)


def train_local(
    run_dir: Path, dataset: PlaceDataset, cloud_cfg: CloudNetworkConfig, cfg: LocalTrainConfig, seed: int,
    progress: bool = True, device: torch.device | str = "cpu", workers: int = 0,
) -> Path:
    run = StageRun(run_dir, LOCAL_STAGE, ["voxels", "lr"], device)
    if run.finished:
        return run.model_path
    teacher, images, train_idx = teacher_and_images(run_dir, dataset, progress, device)
    calibration = dataset.header.calibration
    torch.manual_seed(seed)
    use_sparse_backend(cfg.sparse_backend, device)
    net = CloudNetwork(calibration, cloud_cfg, cfg.sparse_backend).to(device)
    optimizer, scheduler = adam_with_step_decay(net.parameters(), cfg)

    def load(epoch: int, position: int, batch: np.ndarray) -> tuple[torch.Tensor, tuple[torch.Tensor, ...], int]:
        return prepare_local_batch(dataset, images, net, cfg.augment, batch_generator(seed, epoch, position), batch)

    def step(batch: tuple[torch.Tensor, tuple[torch.Tensor, ...], int]):
        projected, loss = local_forward(net, teacher, batch, cfg.precision, device)
        return loss, {"loss": float(loss.detach()), "voxels": int(projected.features.shape[0])}

    steps = fit(
        run, net, optimizer, scheduler, cfg.epochs,
        lambda epoch: prepared(shuffled_batches(train_idx, cfg.batch_size, seed, epoch), partial(load, epoch), workers,
                               device),
        step, "stage 2 local", progress, precision=cfg.precision,
    )
    run.finish(cloud_checkpoint(net, cloud_cfg, calibration),
               {"epochs": cfg.epochs, "steps": steps, "train_samples": len(train_idx)})
    return run.model_path

