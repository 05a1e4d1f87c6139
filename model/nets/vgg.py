"""VGG16 (Simonyan & Zisserman 2015, configuration D, no batch norm) convolutional trunk with torchvision's names.

Cattaneo et al. 2020 distil from a VGG16 image teacher. The layout is torchvision's `vgg16().features`, a flat
Sequential of Conv2d/ReLU/MaxPool2d whose indices are the checkpoint's key names (`features.0.weight` ...
`features.28.bias`), cut after conv5_3's ReLU (`features[:30]`, i.e. without the fifth max-pool): 512 channels
at stride 16. So torchvision's ImageNet `vgg16` state dict loads strictly once its classifier is dropped.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from model.nets.backbone import CNNBackbone, load_state_dict_strictly, read_state_dict, torchvision_init

# Configuration D: output channels of each 3x3 conv, "M" a 2x2 max-pool of stride 2.
_VGG16_CONFIG: tuple[int | str, ...] = (
    64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M",
)
# Modules of torchvision's `features` kept: everything up to and including conv5_3's ReLU (index 29).
KEPT_MODULES = 30


def _features() -> list[nn.Module]:
    """All 31 modules of torchvision's `vgg16().features` (13 conv + 13 ReLU + 5 max-pool)."""
    layers: list[nn.Module] = []
    channels = 3
    for item in _VGG16_CONFIG:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            out = int(item)
            layers += [nn.Conv2d(channels, out, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            channels = out
    return layers


class VGG16Features(CNNBackbone):
    """VGG16 conv1_1 ... conv5_3 + ReLU; forward_features -> B x 512 x H/16 x W/16."""

    def __init__(self):
        super().__init__()
        self.out_channels = 512
        self.feature_stride = 16
        self.features = nn.Sequential(*_features()[:KEPT_MODULES])
        torchvision_init(self)

    @torch.jit.export
    def forward_features(self, x: Tensor) -> Tensor:
        return self.features(x)


def load_vgg16_weights(model: VGG16Features, path: str | Path) -> None:
    """Strictly load torchvision-layout VGG16 weights; `classifier.*` and modules past the cut are dropped.

    Every `features.N.weight/bias` of the kept convs must be present with the right shape; anything else raises
    VxpError naming the file and the keys.
    """
    state = read_state_dict(path, "VGG16")
    keep = len(model.features)

    def dropped(key: str) -> bool:
        parts = key.split(".")
        if parts[0] == "classifier":
            return True
        return len(parts) > 1 and parts[0] == "features" and parts[1].isdigit() and int(parts[1]) >= keep

    load_state_dict_strictly(model, {k: v for k, v in state.items() if not dropped(k)}, str(path))
