"""LIP-Loc's LiDAR encoder (Shubodh et al., 2024): the scan's range image read by an image network.

    points -> range image (model/nets/range_image.py, cropped to the camera's view) -> resized to the encoder's
    input -> ImageNetwork (backbone -> global average pooling -> projection head, model/nets/image_network.py)
Its image encoder is an ImageNetwork of the same kind on the camera image; the two are trained together with the
CLIP loss (model/train/losses.py clip_loss) on their raw embeddings (`embed`) and retrieve with the L2-normalised
ones (`forward`), so that Euclidean distance ranks as the cosine similarity the loss' dot products shape.
The module compiles with torch.jit.script, so the exported `cloud_encoder.pt` maps raw points to a descriptor as
VXP's does.
"""

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.nets.image_network import ImageNetwork, ImageNetworkConfig, build_image_network
from model.nets.range_image import RangeImage, RangeImageConfig
from model.nets.voxelize import as_cloud_list


@dataclass(frozen=True)
class RangeImageNetworkConfig:
    range_image: RangeImageConfig = field(default_factory=RangeImageConfig)
    # image_height x image_width is the size the range image is resized to
    encoder: ImageNetworkConfig = field(default_factory=lambda: ImageNetworkConfig(
        backbone="mobilenet", image_height=128, image_width=160, mobilenet_stride=16, pool="avg", head="projection",
        normalize=True))


class RangeImageNetwork(nn.Module):
    def __init__(self, range_image: RangeImageConfig, encoder: ImageNetwork, input_height: int, input_width: int):
        super().__init__()
        self.range_image = RangeImage(range_image)
        self.encoder = encoder
        self.input_height = int(input_height)
        self.input_width = int(input_width)

    @torch.jit.export
    def images(self, clouds: list[Tensor]) -> Tensor:
        """Clouds -> B x 3 x input_height x input_width range images in [0, 1] (the training pipeline runs this part
        ahead of the step)."""
        batch = self.range_image.batch(as_cloud_list(clouds))
        return F.interpolate(batch, size=(self.input_height, self.input_width), mode="bilinear", align_corners=False)

    @torch.jit.export
    def embed(self, images: Tensor) -> Tensor:
        """Range images -> B x D raw embeddings (what the CLIP loss compares)."""
        return self.encoder.embed(images)[1]

    def forward(self, clouds: Tensor | list[Tensor]) -> Tensor:
        """B x D descriptors, L2-normalised when the encoder's are (B = 1 for a single cloud)."""
        return self.encoder(self.images(as_cloud_list(clouds)))[1]


def build_range_image_network(cfg: RangeImageNetworkConfig) -> RangeImageNetwork:
    encoder = build_image_network(cfg.encoder)
    return RangeImageNetwork(cfg.range_image, encoder, cfg.encoder.image_height, cfg.encoder.image_width)
