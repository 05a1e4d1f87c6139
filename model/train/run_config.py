"""The configuration of a VXP run: both networks and the three training stages, read from a preset.

Presets live in model/presets/: `paper` holds every value of the reference; `cpu` is the CPU-sized variant that
trains all three stages on the `small` synthetic town on 2 cores (what it shrinks is written in the file).
The cloud network's output channels and feature-map size are not configured: they are derived from the image
network (D and h x w of its local map), since stage 2 regresses exactly that map.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from model.config import config_from_file, load_config, parse_overrides, save_config
from model.errors import VxpError
from model.nets.cloud_network import CloudNetworkConfig
from model.nets.image_network import ImageNetworkConfig
from model.nets.loaders import CONFIG_NAME, run_config_path
from model.nets.voxel_network import SPARSE_BACKENDS
from model.train.augment import CloudAugmentConfig, ScanAugmentConfig
from model.train.image_stage import ImageTrainConfig
from model.train.runner import OptimizerConfig, check_precision


def check_sparse_backend(backend: str, section: str) -> None:
    if backend not in SPARSE_BACKENDS:
        raise VxpError(f"{section}.sparse_backend must be one of {', '.join(SPARSE_BACKENDS)}, got {backend!r}")


@dataclass(frozen=True)
class LocalTrainConfig(OptimizerConfig):
    """Stage 2 (reference: Adam lr 1e-4, weight decay 1e-6, batch 8, 30 epochs, x0.95 every 2 epochs)."""

    batch_size: int = 8
    augment: ScanAugmentConfig = field(default_factory=ScanAugmentConfig)  # none by default, as the reference
    precision: str = "fp32"  # fp32 | bf16 | fp16: the cloud encoder under autocast (model/train/runner.py)
    sparse_backend: str = "torch"  # torch (this project's, exports to TorchScript) | spconv (where installed)

    def __post_init__(self) -> None:
        check_precision(self.precision, "train_local")
        check_sparse_backend(self.sparse_backend, "train_local")


@dataclass(frozen=True)
class GlobalTrainConfig(OptimizerConfig):
    """Stage 3. The reference gives no optimiser values for this stage; stage 2's are used.
    init: "local" starts from the stage-2 weights (VXP); "scratch" is the paper's global-only ablation.
    head: how the Linear head (new in stage 3) starts: "random" (PyTorch's default; the reference says
    nothing) or "least_squares", fitted in closed form to the teacher's descriptors on the encoder's pooled
    features before fine-tuning (model/train/global_stage.py says why).
    recalibrate_bias: after the last epoch, shift the head's bias by the mean residual (teacher minus cloud
    descriptor) of the training samples as evaluation computes them (eval mode, no augmentation), the
    least-squares bias for the trained weights. Not in the reference; model/train/global_stage.py says why.
    contrast: the weight of a cross-modal InfoNCE term beside eq. 5's regression (0: the paper's loss alone;
    model/train/losses.py cross_modal_contrast), against every training image's descriptor, at
    `contrast_temperature` (in squared descriptor distance)."""

    batch_size: int = 8
    init: Literal["local", "scratch"] = "local"
    head: Literal["random", "least_squares"] = "random"
    recalibrate_bias: bool = False
    contrast: float = 0.0
    contrast_temperature: float = 1.0
    augment: CloudAugmentConfig = field(default_factory=CloudAugmentConfig)
    precision: str = "fp32"  # as in LocalTrainConfig
    sparse_backend: str = "torch"  # as in LocalTrainConfig; the weights are the same whichever trained them

    def __post_init__(self) -> None:
        check_precision(self.precision, "train_global")
        check_sparse_backend(self.sparse_backend, "train_global")
        if self.contrast < 0 or self.contrast_temperature <= 0:
            raise VxpError(f"train_global.contrast must be >= 0 and contrast_temperature > 0, got {self.contrast} and "
                           f"{self.contrast_temperature}")


@dataclass(frozen=True)
class RunConfig:
    dataset: str
    seed: int = 0
    image: ImageNetworkConfig = field(default_factory=ImageNetworkConfig)
    cloud: CloudNetworkConfig = field(default_factory=CloudNetworkConfig)
    train_image: ImageTrainConfig = field(default_factory=ImageTrainConfig)
    train_local: LocalTrainConfig = field(default_factory=LocalTrainConfig)
    train_global: GlobalTrainConfig = field(default_factory=GlobalTrainConfig)

    def __post_init__(self) -> None:
        # Derived from the image network (see the module docstring): whatever a file says is replaced.
        network = dataclasses.replace(self.cloud.network, out_channels=self.image.feature_dim)
        object.__setattr__(self, "cloud", dataclasses.replace(self.cloud, feature_map=self.image.grid, network=network))


# A relative `image.pretrained` in a preset names package data of `model` (model/nets/weights/).
MODEL_PACKAGE = Path(__file__).resolve().parents[1]


def new_run_config(dataset: Path | str, preset: str = "cpu", overrides: list[str] | None = None) -> RunConfig:
    """A preset (or YAML file) plus overrides, for a dataset. A relative `image.pretrained` path is relative to
    the installed `model` package when a preset sets it, to the working folder when an override does; the run's
    config.yaml records it absolute."""
    extra = parse_overrides(overrides)
    image = extra.get("image")
    if isinstance(image, dict) and isinstance(image.get("pretrained"), str):
        image["pretrained"] = str(Path(image["pretrained"]).resolve())
    cfg = load_config(RunConfig, preset, {**extra, "dataset": str(Path(dataset).resolve())})
    pretrained = cfg.image.pretrained
    if pretrained is not None and not Path(pretrained).is_absolute():
        image = dataclasses.replace(cfg.image, pretrained=str((MODEL_PACKAGE / pretrained).resolve()))
        cfg = dataclasses.replace(cfg, image=image)
    if cfg.image.pretrained is not None and not Path(cfg.image.pretrained).is_file():
        raise VxpError(f"image.pretrained: weights file {cfg.image.pretrained} not found")
    return cfg


def save_run_config(run_dir: Path, cfg: RunConfig) -> str:
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    return save_config(cfg, Path(run_dir) / CONFIG_NAME)


def read_run_config(run_dir: Path) -> RunConfig:
    return config_from_file(RunConfig, run_config_path(run_dir))
