"""Stage 3: cross-modal global descriptor training (paper Sec. "Cross-Modal Global Descriptor Training", eq. 5).

The whole cloud network (initialised from stage 2, or from scratch for the global-only ablation) learns to give
the frozen image network's descriptor of the same place: GeM over the projected voxels -> Linear -> Smooth L1.
Augmentation: a random rigid transform of the cloud, and image and cloud mirrored together with p = 0.5.
The baseline of Cattaneo et al. trains its student here the same way (from scratch, with its own network:
model/nets/cattaneo_network.py), since its loss is this one.

The head is new in this stage. With a random head the first steps' gradients are large and mostly noise, and
fine-tuning through them undoes what stage 2 taught the encoder: a linear fit on the stage-2 features alone copies
the teacher's descriptors better than that fine-tuning ends with (benchmarks/synthetic-one-town.md).
`head: least_squares` therefore starts the head at the ridge regression on the encoder's pooled features, where
the teacher's descriptors are: the "linear probe, then fine-tune" recipe.

The trained network is used in eval mode on unaugmented clouds, while it was fitted in train mode (BatchNorm on
batch statistics) on augmented ones with an L1-type loss; its cloud descriptors then sit off the image
descriptors by a common offset, and in cross-modal retrieval with Euclidean distance a common offset favours the
database entries that lie along it. `recalibrate_bias` removes it after the last epoch: the head's bias is shifted
by the training samples' mean residual as evaluation computes it (the least-squares bias for the trained weights).
Same-modality retrieval is unchanged (a common shift cancels in the distance). The offset and what removing it
does to recall: benchmarks/validation.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.data.format import PlaceDataset
from model.data.geometry import negative_mask
from model.data.loading import ImageCache, cloud_tensor
from model.data.pipeline import batch_generator, prepared
from model.errors import VxpError
from model.nets.cattaneo_network import CattaneoNetwork
from model.nets.cloud_network import CloudNetwork
from model.nets.image_network import ImageNetwork
from model.nets.loaders import (
    GLOBAL_STAGE,
    LOCAL_STAGE,
    CloudNetworkConfigs,
    build_cloud_network,
    checkpoint_path,
    cloud_checkpoint,
    load_cloud_network,
)
from model.train.augment import CloudAugmentConfig, joint_mirror, random_rigid
from model.train.local_stage import encode_prepared, teacher_and_images
from model.train.losses import cross_modal_contrast, global_loss
from model.train.run_config import GlobalTrainConfig
from model.train.runner import StageRun, adam_with_step_decay, fit, shuffled_batches, use_sparse_backend


def prepare_global_batch(
    dataset: PlaceDataset, images: ImageCache, net: CloudNetwork | CattaneoNetwork, augment: CloudAugmentConfig,
    rng: torch.Generator,
    batch: np.ndarray,
) -> tuple[torch.Tensor, tuple[torch.Tensor, ...], int]:
    """In the input pipeline, on the CPU: each pair jointly augmented (rigid motion, mirror), the images stacked and
    the clouds voxelised."""
    pairs = []
    for i in batch:
        image, cloud = images.tensor(i), random_rigid(cloud_tensor(dataset, i), augment, rng)
        if float(torch.rand((), generator=rng)) < augment.mirror_p:
            image, cloud = joint_mirror(image, cloud)
        pairs.append((image, cloud))
    return torch.stack([image for image, _ in pairs]), net.voxelize([cloud for _, cloud in pairs]), len(pairs)


@dataclass(frozen=True)
class ImageBank:
    """The frozen teacher's descriptors of every training image: the other places of the contrast term."""

    descriptors: torch.Tensor  # N x D, on the training device
    xy: np.ndarray  # N x 2, their places
    negative_m: float  # a bank row farther than this from a sample is not of its place
    weight: float
    temperature: float

    def negatives(self, batch_xy: np.ndarray) -> torch.Tensor:
        """B x N: which bank rows are of other places than each sample's (computed in the input pipeline)."""
        return torch.from_numpy(negative_mask(batch_xy, self.xy, self.negative_m))

    def loss(self, descriptors: torch.Tensor, target: torch.Tensor, negatives: torch.Tensor) -> torch.Tensor:
        bank_negatives = negatives.to(descriptors.device)
        return self.weight * cross_modal_contrast(descriptors, target, self.descriptors, bank_negatives,
                                                  self.temperature)


def image_bank(
    dataset: PlaceDataset, teacher: ImageNetwork, images: ImageCache, indices: np.ndarray, cfg: GlobalTrainConfig,
    device: torch.device | str, progress: bool = True, batch_size: int = 64,
) -> ImageBank:
    negative_m = dataset.header.train.negative_m
    if negative_m is None:
        raise VxpError("train_global.contrast needs negative_m in the dataset header's train thresholds")
    with torch.no_grad():
        rows = [teacher(images.batch(indices[start : start + batch_size]).to(device))[1]
                for start in tqdm(range(0, len(indices), batch_size), desc="stage 3 image bank", disable=not progress,
                                  leave=False)]
    return ImageBank(torch.cat(rows), dataset.positions(indices), negative_m, cfg.contrast, cfg.contrast_temperature)


def global_forward(
    net: CloudNetwork | CattaneoNetwork, teacher: ImageNetwork, batch: tuple, precision: str,
    device: torch.device | str, bank: ImageBank | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A prepared batch on the device: the teacher's descriptors, the cloud descriptors, the global loss (with
    the contrast term against `bank` when given; the batch then ends with its B x N bank negatives)."""
    image_batch, voxelized, size = batch[:3]
    with torch.no_grad():
        _, target = teacher(image_batch.to(device, non_blocking=True))
    descriptors = net.describe_encoded(encode_prepared(net, voxelized, size, precision, device), size)
    loss = global_loss(descriptors, target)
    if bank is not None:
        loss = loss + bank.loss(descriptors, target, batch[3])
    return descriptors, loss


def train_global(
    run_dir: Path, dataset: PlaceDataset, cloud_cfg: CloudNetworkConfigs, cfg: GlobalTrainConfig, seed: int,
    progress: bool = True, device: torch.device | str = "cpu", workers: int = 0,
) -> Path:
    run = StageRun(run_dir, GLOBAL_STAGE, ["lr"], device)
    if run.finished:
        return run.model_path
    teacher, images, train_idx = teacher_and_images(run_dir, dataset, progress, device)
    calibration = dataset.header.calibration
    torch.manual_seed(seed)
    use_sparse_backend(cfg.sparse_backend, device)
    if cfg.init == "local":
        net = load_cloud_network(checkpoint_path(run_dir, LOCAL_STAGE), cfg.sparse_backend).train()
    else:
        net = build_cloud_network(cloud_cfg, calibration, cfg.sparse_backend)
    net.to(device)
    if cfg.head == "least_squares" and not run.resumable:
        # epoch 0's batches: the batch statistics the first steps will see
        least_squares_head(net, dataset, teacher, images, shuffled_batches(train_idx, cfg.batch_size, seed, 0),
                           progress)
    optimizer, scheduler = adam_with_step_decay(net.parameters(), cfg)
    bank = image_bank(dataset, teacher, images, train_idx, cfg, device, progress) if cfg.contrast else None

    def load(epoch: int, position: int, batch: np.ndarray) -> tuple:
        prepared = prepare_global_batch(dataset, images, net, cfg.augment, batch_generator(seed, epoch, position),
                                        batch)
        return prepared if bank is None else (*prepared, bank.negatives(dataset.positions(batch)))

    def step(batch: tuple):
        _, loss = global_forward(net, teacher, batch, cfg.precision, device, bank)
        return loss, {"loss": float(loss.detach())}

    steps = fit(
        run, net, optimizer, scheduler, cfg.epochs,
        lambda epoch: prepared(shuffled_batches(train_idx, cfg.batch_size, seed, epoch), partial(load, epoch), workers,
                               device),
        step, "stage 3 global", progress, precision=cfg.precision,
    )
    summary = {"epochs": cfg.epochs, "steps": steps, "train_samples": len(train_idx), "init": cfg.init}
    if cfg.recalibrate_bias:
        shift = recalibrate_bias(net, dataset, teacher, images, train_idx, cfg.batch_size, progress)
        summary["bias_shift_norm"] = round(float(shift.norm()), 6)
    run.finish(cloud_checkpoint(net, cloud_cfg, calibration), summary)
    return run.model_path


def least_squares_head(
    net: CloudNetwork,
    dataset: PlaceDataset,
    teacher: ImageNetwork,
    images: ImageCache,
    batches: list[np.ndarray],
    progress: bool = True,
    ridge: float = 1e-3,
) -> None:
    """Set net.head to the ridge regression of the teacher's descriptors on the encoder's GeM-pooled projected
    voxel features of the samples in `batches` (no augmentation). The ridge is relative to the features' mean
    energy, so it does not depend on their scale; the bias is not penalised.

    The features are computed as the training steps will compute them, in train mode (BatchNorm on batch
    statistics): a network from scratch has running statistics that describe nothing yet, and a head fitted to
    eval-mode features would start the global-only ablation with a loss far above its mean-prediction loss
    (benchmarks/synthetic-one-town.md). The running statistics those passes update are put back."""
    device = net.head.weight.device
    buffers = {name: buffer.clone() for name, buffer in net.named_buffers()}
    was_training = net.training
    net.train()
    pooled, targets = [], []
    with torch.no_grad():
        for batch in tqdm(batches, desc="stage 3 least-squares head", disable=not progress, leave=False):
            projected = net.local_features([cloud_tensor(dataset, i).to(device) for i in batch])
            pooled.append(net.gem.pool_segments(projected.features, projected.batch, len(batch)).double())
            targets.append(teacher(images.batch(batch).to(device))[1].double())
        for name, buffer in net.named_buffers():
            buffer.copy_(buffers[name])
    x, y = torch.cat(pooled), torch.cat(targets)
    x_mean, y_mean = x.mean(0), y.mean(0)
    xc = x - x_mean
    gram = xc.T @ xc
    penalty = ridge * float(gram.diagonal().mean()) + 1e-12
    identity = torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
    weight = torch.linalg.solve(gram + penalty * identity, xc.T @ (y - y_mean)).T
    with torch.no_grad():
        net.head.weight.copy_(weight.float())
        net.head.bias.copy_((y_mean - weight @ x_mean).float())
    net.train(was_training)


def recalibrate_bias(
    net: CloudNetwork | CattaneoNetwork,
    dataset: PlaceDataset,
    teacher: ImageNetwork,
    images: ImageCache,
    indices: np.ndarray,
    batch_size: int = 8,
    progress: bool = True,
) -> torch.Tensor:
    """Shift net.head.bias by the mean of (teacher descriptor - cloud descriptor) over `indices`, both computed as
    evaluation computes them (eval mode, no augmentation); returns the shift. After it, the mean residual over
    those samples is zero: for the trained weights this bias has the least squared error. Leaves net in eval
    mode."""
    net.eval()
    device = net.head.bias.device
    residual = torch.zeros(net.head.bias.shape, dtype=torch.float64, device=device)
    with torch.no_grad():
        for start in tqdm(range(0, len(indices), batch_size), desc="stage 3 bias recalibration", disable=not progress,
                          leave=False):
            batch = indices[start : start + batch_size]
            predicted = net([cloud_tensor(dataset, i).to(device) for i in batch])
            residual += (teacher(images.batch(batch).to(device))[1] - predicted).double().sum(0)
        shift = (residual / len(indices)).float()
        net.head.bias.add_(shift)
    return shift
