"""The configuration of a run: the method, its networks and its training stages, read from a preset.

Presets live in model/presets/: `paper` holds every value of docs/reference.md; `cpu` is the CPU-sized variant that
trains all three stages on the `small` synthetic town on 2 cores (what it shrinks is written in the file).
The cloud network's output channels and feature-map size are not configured: they are derived from the image
network (D and h x w of its local map), since stage 2 regresses exactly that map.

`method` picks what is trained (METHOD_STAGES): VXP's three stages, or one of the paper's baselines, trained and
evaluated the same way (issue 22): Cattaneo et al. (2020), the image network as a teacher and the `cattaneo`
student regressing its descriptor in the global stage; LIP-Loc (2024), the image network and the `liploc`
range-image encoder trained together by `train_liploc`. A run's checkpoints are laid out alike whatever the
method (model/nets/loaders.py), so evaluation and export need not know it. The sections of the other methods are
null.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from model.config import config_from_file, load_config, parse_overrides, save_config
from model.errors import VxpError
from model.nets.cattaneo_network import CattaneoNetworkConfig
from model.nets.cloud_network import CloudNetworkConfig
from model.nets.image_network import ImageNetworkConfig
from model.nets.liploc_network import RangeImageNetworkConfig
from model.nets.loaders import CONFIG_NAME, CloudNetworkConfigs, run_config_path
from model.nets.voxel_network import SPARSE_BACKENDS
from model.train.augment import CloudAugmentConfig, CutoutConfig, ScanAugmentConfig
from model.train.image_stage import ImageTrainConfig
from model.train.runner import OptimizerConfig, check_precision


def check_sparse_backend(backend: str, section: str) -> None:
    if backend not in SPARSE_BACKENDS:
        raise VxpError(f"{section}.sparse_backend must be one of {', '.join(SPARSE_BACKENDS)}, got {backend!r}")


@dataclass(frozen=True)
class LocalTrainConfig(OptimizerConfig):
    """Stage 2 (docs/reference.md#optimisers: Adam lr 1e-4, weight decay 1e-6, batch 8, 30 epochs, x0.95 every 2
    epochs)."""

    batch_size: int = 8
    # no augmentation by default (docs/reference.md#augmentation)
    augment: ScanAugmentConfig = field(default_factory=ScanAugmentConfig)
    precision: str = "fp32"  # fp32 | bf16 | fp16: the cloud encoder under autocast (model/train/runner.py)
    sparse_backend: str = "torch"  # torch (this project's, exports to TorchScript) | spconv (where installed)

    def __post_init__(self) -> None:
        check_precision(self.precision, "train_local")
        check_sparse_backend(self.sparse_backend, "train_local")


@dataclass(frozen=True)
class GlobalTrainConfig(OptimizerConfig):
    """Stage 3. No optimiser values are given for this stage (docs/reference.md#optimisers); stage 2's are used.
    init: "local" starts from the stage-2 weights (VXP); "scratch" is the paper's global-only ablation.
    head: how the Linear head (new in stage 3) starts: "random" (PyTorch's default; the paper and its
    release say nothing) or "least_squares", fitted in closed form to the teacher's descriptors on the encoder's pooled
    features before fine-tuning (model/train/global_stage.py says why).
    recalibrate_bias: after the last epoch, shift the head's bias by the mean residual (teacher minus cloud
    descriptor) of the training samples as evaluation computes them (eval mode, no augmentation), the
    least-squares bias for the trained weights. Not in the paper or its release; model/train/global_stage.py says why.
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
class LipLocTrainConfig(OptimizerConfig):
    """LIP-Loc's one stage: both encoders trained together with the CLIP loss on batches of image-scan pairs, the
    pair of the same timestamp the only positive (model/train/liploc_stage.py).
    optimizer: "adam" (one learning rate, `lr`, for every parameter) or "adamw" with a learning rate per module, as
    the authors' public code: the camera encoder's backbone at `lr_image_encoder`, the LiDAR encoder's backbone at
    `lr_cloud_encoder`, everything else (the projection heads) at `lr_heads`, each group at `weight_decay`.
    schedule: "step" (x lr_decay every lr_decay_every epochs) or "plateau" (torch's ReduceLROnPlateau on the epoch's
    mean training loss, the stage having no validation loss: x plateau_factor after plateau_patience epochs
    without improvement; the defaults are torch's).
    cutout: a random rectangle of the camera image and, drawn independently, of the range image set to zero
    (model/train/augment.py random_cutout; off by default)."""

    batch_size: int = 32
    temperature: float = 1.0
    precision: str = "fp32"  # autocast of both encoders' forward: fp32 | bf16 | fp16
    optimizer: Literal["adam", "adamw"] = "adam"
    lr_image_encoder: float = 1e-5  # the lr_* are optimizer adamw's
    lr_cloud_encoder: float = 1e-4
    lr_heads: float = 1e-3
    schedule: Literal["step", "plateau"] = "step"
    plateau_factor: float = 0.1
    plateau_patience: int = 10
    cutout: CutoutConfig = field(default_factory=CutoutConfig)

    def __post_init__(self) -> None:
        check_precision(self.precision, "train_liploc")
        if self.batch_size < 2 or self.temperature <= 0:
            raise VxpError(f"train_liploc: batch_size must be >= 2 and temperature > 0, got {self.batch_size} and "
                           f"{self.temperature}")
        if min(self.lr_image_encoder, self.lr_cloud_encoder, self.lr_heads) <= 0:
            raise VxpError("train_liploc: lr_image_encoder, lr_cloud_encoder and lr_heads must be > 0")
        if not 0 < self.plateau_factor < 1 or self.plateau_patience < 0:
            raise VxpError(f"train_liploc: plateau_factor must be in (0, 1) and plateau_patience >= 0, got "
                           f"{self.plateau_factor} and {self.plateau_patience}")


METHODS = ("vxp", "cattaneo", "liploc")
METHOD_STAGES = {"vxp": ("image", "local", "global"), "cattaneo": ("image", "global"), "liploc": ("liploc",)}


@dataclass(frozen=True)
class RunConfig:
    dataset: str
    seed: int = 0
    method: str = "vxp"
    image: ImageNetworkConfig = field(default_factory=ImageNetworkConfig)
    cloud: CloudNetworkConfig = field(default_factory=CloudNetworkConfig)
    train_image: ImageTrainConfig = field(default_factory=ImageTrainConfig)
    train_local: LocalTrainConfig = field(default_factory=LocalTrainConfig)
    train_global: GlobalTrainConfig = field(default_factory=GlobalTrainConfig)
    cattaneo: CattaneoNetworkConfig | None = None  # method cattaneo: its student, trained by train_global
    liploc: RangeImageNetworkConfig | None = None  # method liploc: its range-image encoder
    train_liploc: LipLocTrainConfig | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise VxpError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        # Derived from the image network (see the module docstring): whatever a file says is replaced.
        network = dataclasses.replace(self.cloud.network, out_channels=self.image.feature_dim)
        object.__setattr__(self, "cloud", dataclasses.replace(self.cloud, feature_map=self.image.grid, network=network))
        if self.method == "cattaneo":
            if self.cattaneo is None:
                object.__setattr__(self, "cattaneo", CattaneoNetworkConfig())
            if self.train_global.init != "scratch" or self.train_global.head != "random":
                raise VxpError("method cattaneo trains its student from scratch: train_global.init must be scratch and"
                               " train_global.head random")
        if self.method == "liploc":
            for name, default in (("liploc", RangeImageNetworkConfig), ("train_liploc", LipLocTrainConfig)):
                if getattr(self, name) is None:
                    object.__setattr__(self, name, default())
        student = {"vxp": self.cloud, "cattaneo": self.cattaneo, "liploc": self.liploc and self.liploc.encoder}
        if student[self.method].descriptor_dim != self.image.descriptor_dim:
            raise VxpError(f"method {self.method}: the cloud descriptor must be as wide as the image descriptor "
                           f"({self.image.descriptor_dim})")

    @property
    def stages(self) -> tuple[str, ...]:
        """The training stages of the run's method, in order."""
        return METHOD_STAGES[self.method]

    def check_stage(self, stage: str, run_dir: Path | str) -> None:
        """VxpError unless `stage` is one of the method's."""
        if stage not in self.stages:
            raise VxpError(f"{run_dir}: method {self.method} has no {stage} stage"
                           f" (its stages: {', '.join(self.stages)})")

    @property
    def cloud_network(self) -> CloudNetworkConfigs:
        """The config of the cloud network the run's global stage trains (VXP's or the Cattaneo student)."""
        return self.cattaneo if self.method == "cattaneo" else self.cloud


# A relative `image.pretrained` in a preset names package data of `model` (model/nets/weights/).
MODEL_PACKAGE = Path(__file__).resolve().parents[1]


def new_run_config(dataset: Path | str, preset: str = "cpu", overrides: list[str] | None = None) -> RunConfig:
    """A preset (or YAML file) plus overrides, for a dataset. A relative `pretrained` path of an image network
    (`image.pretrained`, `liploc.encoder.pretrained`) is relative to the installed `model` package when a preset
    sets it, to the working folder when an override does; the run's config.yaml records it absolute."""
    extra = parse_overrides(overrides)
    for section in _pretrained_sections(extra):
        if isinstance(section.get("pretrained"), str):
            section["pretrained"] = str(Path(section["pretrained"]).resolve())
    cfg = load_config(RunConfig, preset, {**extra, "dataset": str(Path(dataset).resolve())})
    image = _with_weights_path(cfg.image, "image")
    liploc = cfg.liploc and dataclasses.replace(cfg.liploc, encoder=_with_weights_path(cfg.liploc.encoder,
                                                                                         "liploc.encoder"))
    return dataclasses.replace(cfg, image=image, liploc=liploc)


def _pretrained_sections(extra: dict) -> list[dict]:
    """The override sections that configure an image network (whose `pretrained` names a weights file)."""
    image, liploc = extra.get("image"), extra.get("liploc")
    encoder = liploc.get("encoder") if isinstance(liploc, dict) else None
    return [section for section in (image, encoder) if isinstance(section, dict)]


def _with_weights_path(net: ImageNetworkConfig, where: str) -> ImageNetworkConfig:
    """The image network with its `pretrained` path absolute (a relative one is inside the `model` package),
    checked to exist."""
    pretrained = net.pretrained
    if pretrained is not None and not Path(pretrained).is_absolute():
        net = dataclasses.replace(net, pretrained=str((MODEL_PACKAGE / pretrained).resolve()))
    if net.pretrained is not None and not Path(net.pretrained).is_file():
        raise VxpError(f"{where}.pretrained: weights file {net.pretrained} not found")
    return net


def save_run_config(run_dir: Path, cfg: RunConfig) -> str:
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    return save_config(cfg, Path(run_dir) / CONFIG_NAME)


def read_run_config(run_dir: Path) -> RunConfig:
    return config_from_file(RunConfig, run_config_path(run_dir))
