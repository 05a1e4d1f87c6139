"""LIP-Loc (Shubodh et al., 2024): a CLIP-style pair of encoders, camera image and LiDAR range image, each an image
backbone followed by a projection head into one 256-d embedding space (trained with the CLIP loss,
model/train/losses.py clip_loss).

    ProjectionHead: Linear(E, 256) -> GELU -> Linear(256, 256) -> dropout 0.1 -> + the first Linear's output ->
                    LayerNorm
    LiDAR encoder:  points -> range image (model/nets/range_image.py, cropped to the camera's view) -> resized to
                    the backbone's input -> backbone -> global average pool -> ProjectionHead
Training compares the raw embeddings (`embed`); retrieval uses them L2-normalised (`forward`), so that Euclidean
distance ranks as cosine similarity, the space the loss' dot products shape.
The LiDAR encoder compiles with torch.jit.script, so the exported `cloud_encoder.pt` maps raw points to a
descriptor as VXP's does.
"""

from typing import List, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.nets.range_image import RangeImage, RangeImageConfig
from model.nets.voxelize import as_cloud_list

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ProjectionHead(nn.Module):
    def __init__(self, embedding_dim: int, projection_dim: int = 256, dropout: float = 0.1):
        super().__init__()
        self.projection = nn.Linear(embedding_dim, projection_dim)
        self.fc = nn.Linear(projection_dim, projection_dim)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(projection_dim)

    def forward(self, x: Tensor) -> Tensor:
        projected = self.projection(x)
        return self.norm(self.dropout(self.fc(F.gelu(projected))) + projected)


class RangeImageNetwork(nn.Module):
    """LIP-Loc's LiDAR encoder on an image backbone (a module with forward_features: B x 3 x H x W -> B x E x h x w,
    ImageNet-normalised input, as model/nets/mobilenet.py's)."""

    def __init__(self, range_image: RangeImageConfig, backbone: nn.Module, feature_dim: int,
                 input_size: Tuple[int, int], descriptor_dim: int = 256, dropout: float = 0.1):
        super().__init__()
        self.range_image = RangeImage(range_image)
        self.backbone = backbone
        self.head = ProjectionHead(feature_dim, descriptor_dim, dropout)
        self.input_height = int(input_size[0])
        self.input_width = int(input_size[1])
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @torch.jit.export
    def images(self, clouds: List[Tensor]) -> Tensor:
        """Clouds -> B x 3 x input_height x input_width range images in [0, 1] (the training pipeline runs this part
        ahead of the step)."""
        batch = self.range_image.batch(as_cloud_list(clouds))
        return F.interpolate(batch, size=(self.input_height, self.input_width), mode="bilinear", align_corners=False)

    @torch.jit.export
    def embed(self, images: Tensor) -> Tensor:
        """Range images -> B x descriptor_dim raw embeddings (what the CLIP loss compares)."""
        features = self.backbone.forward_features((images - self.mean) / self.std)
        return self.head(features.mean(dim=(2, 3)))

    def forward(self, clouds: Union[Tensor, List[Tensor]]) -> Tensor:
        """B x descriptor_dim L2-normalised descriptors (B = 1 for a single cloud)."""
        return F.normalize(self.embed(self.images(as_cloud_list(clouds))), dim=1)
