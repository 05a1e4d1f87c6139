"""The image network: backbone local map -> pooling -> head -> global descriptor. VXP's (stage 1, the "teacher")
pools with GeM and ends with a Linear layer; the baselines reuse it with their own backbone, pooling and head
(Cattaneo et al.: VGG16 + GeM + Linear; LIP-Loc: ResNet-50 + average pooling + its projection head, descriptors
L2-normalised).

Input: RGB in [0, 1], B x 3 x H x W. ImageNet mean/std normalisation happens inside the module so an exported
graph (ONNX) carries it. Output: (local map B x D x h x w, descriptor B x 256). The local map is what stage 2
projects voxels onto; VXP's descriptor is NOT L2-normalised (retrieval is by Euclidean distance:
docs/reference.md#image-network).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.errors import VxpError
from model.nets.gem import GeM
from model.nets.mobilenet import TRUNCATION, MobileNetV2Features, load_imagenet_weights
from model.nets.resnet import ResNet50Features, load_resnet50_weights
from model.nets.vgg import VGG16Features, load_vgg16_weights
from model.nets.vit import VisionTransformer, load_dino_checkpoint

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONES = ("vit", "mobilenet", "vgg16", "resnet50")
# the CNN backbones other than MobileNetV2: stride and channels of their local map
CNN_BACKBONES = {"vgg16": (16, 512), "resnet50": (32, 2048)}
POOLS = ("gem", "avg")
HEADS = ("linear", "projection")


class ProjectionHead(nn.Module):
    """LIP-Loc's (and CLIP's) projection head: Linear(E, P) -> GELU -> Linear(P, P) -> dropout -> + the first
    Linear's output -> LayerNorm."""

    def __init__(self, embedding_dim: int, projection_dim: int = 256, dropout: float = 0.1):
        super().__init__()
        self.projection = nn.Linear(embedding_dim, projection_dim)
        self.fc = nn.Linear(projection_dim, projection_dim)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(projection_dim)

    def forward(self, x: Tensor) -> Tensor:
        projected = self.projection(x)
        return self.norm(self.dropout(self.fc(F.gelu(projected))) + projected)


class ImageNetwork(nn.Module):
    def __init__(self, backbone: nn.Module, feature_dim: int, descriptor_dim: int = 256, pool: str = "gem",
                 head: str = "linear", head_dropout: float = 0.1, normalize: bool = False):
        super().__init__()
        self.backbone = backbone
        self.gem = GeM(p=3.0, eps=1e-6) if pool == "gem" else None  # else global average pooling
        self.head = nn.Linear(feature_dim, descriptor_dim) if head == "linear" else ProjectionHead(
            feature_dim, descriptor_dim, head_dropout)
        self.normalize = normalize
        # Not persistent: constants of the method, not learned state, so checkpoints hold weights only.
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def embed(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """image B x 3 x H x W in [0, 1] -> (local map B x D x h x w, the head's output, before any normalisation:
        what LIP-Loc's loss compares)."""
        if image.dim() != 4 or image.size(1) != 3:
            raise ValueError("ImageNetwork expects a B x 3 x H x W RGB batch")
        local_map = self.backbone.forward_features((image - self.mean) / self.std)
        pooled = self.gem(local_map) if self.gem is not None else local_map.mean(dim=(2, 3))
        return local_map, self.head(pooled)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """image B x 3 x H x W in [0, 1] -> (local map B x D x h x w, descriptor B x descriptor_dim)."""
        local_map, descriptor = self.embed(image)
        return local_map, F.normalize(descriptor, dim=1) if self.normalize else descriptor


@dataclass
class ImageNetworkConfig:
    """Everything that fixes the image network's architecture and initial weights."""

    backbone: str = "vit"  # "vit" | "mobilenet" | "vgg16" (Cattaneo et al.) | "resnet50" (LIP-Loc)
    image_height: int = 224
    image_width: int = 224
    vit_patch_size: int = 8
    vit_embed_dim: int = 384
    vit_depth: int = 12
    vit_num_heads: int = 6
    mobilenet_stride: int = 8  # 8 (32 channels) or 16 (96 channels)
    pretrained: str | None = None  # DINO checkpoint (vit) or torchvision-layout weights (CNNs); None = random
    descriptor_dim: int = 256
    pool: str = "gem"  # "gem" (VXP, Cattaneo et al.) | "avg" (LIP-Loc)
    head: str = "linear"  # "linear" (VXP, Cattaneo et al.) | "projection" (LIP-Loc's ProjectionHead)
    head_dropout: float = 0.1  # the projection head's
    normalize: bool = False  # L2-normalise the descriptor (LIP-Loc); VXP's is not

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise VxpError(f"image network: backbone must be one of {', '.join(BACKBONES)}, got {self.backbone!r}")
        if self.backbone == "mobilenet" and self.mobilenet_stride not in TRUNCATION:
            raise VxpError(
                f"image network: mobilenet_stride must be one of {sorted(TRUNCATION)}, got {self.mobilenet_stride}"
            )
        if self.pool not in POOLS or self.head not in HEADS:
            raise VxpError(f"image network: pool must be one of {', '.join(POOLS)} and head one of {', '.join(HEADS)},"
                           f" got {self.pool!r} and {self.head!r}")
        if min(self.image_height, self.image_width, self.descriptor_dim) <= 0:
            raise VxpError("image network: image size and descriptor_dim must be positive")
        if self.image_height % self.stride or self.image_width % self.stride:
            raise VxpError(
                f"image network: image size {self.image_height}x{self.image_width} is not a multiple of the "
                f"{self.backbone} stride {self.stride}"
            )

    @property
    def stride(self) -> int:
        """Input pixels per local-map cell."""
        if self.backbone in CNN_BACKBONES:
            return CNN_BACKBONES[self.backbone][0]
        return self.vit_patch_size if self.backbone == "vit" else self.mobilenet_stride

    @property
    def feature_dim(self) -> int:
        """Channels D of the local map (= the voxel branch's output channels in stages 2 and 3)."""
        if self.backbone in CNN_BACKBONES:
            return CNN_BACKBONES[self.backbone][1]
        return self.vit_embed_dim if self.backbone == "vit" else TRUNCATION[self.mobilenet_stride][1]

    @property
    def grid(self) -> tuple[int, int]:
        """Local-map size h, w."""
        return self.image_height // self.stride, self.image_width // self.stride

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def build_image_network(cfg: ImageNetworkConfig) -> ImageNetwork:
    if cfg.backbone == "vit":
        backbone: nn.Module = VisionTransformer(
            img_size=(cfg.image_height, cfg.image_width), patch_size=cfg.vit_patch_size,
            embed_dim=cfg.vit_embed_dim, depth=cfg.vit_depth, num_heads=cfg.vit_num_heads,
        )
        if cfg.pretrained is not None:
            load_dino_checkpoint(backbone, cfg.pretrained)
    elif cfg.backbone == "mobilenet":
        backbone = MobileNetV2Features(stride=cfg.mobilenet_stride)
        if cfg.pretrained is not None:
            load_imagenet_weights(backbone, cfg.pretrained)
    elif cfg.backbone == "vgg16":
        backbone = VGG16Features()
        if cfg.pretrained is not None:
            load_vgg16_weights(backbone, cfg.pretrained)
    else:
        backbone = ResNet50Features()
        if cfg.pretrained is not None:
            load_resnet50_weights(backbone, cfg.pretrained)
    return ImageNetwork(backbone, cfg.feature_dim, cfg.descriptor_dim, cfg.pool, cfg.head, cfg.head_dropout,
                        cfg.normalize)
