"""ResNet-50 (He et al. 2016) convolutional trunk with torchvision's module names.

LIP-Loc's image encoder is a ResNet-50. The layout is torchvision's `resnet50()` without `avgpool` and `fc`:
a 7x7 stem, a 3x3 max-pool, then `layer1` ... `layer4` of 3, 4, 6, 3 bottleneck blocks. As in torchvision
(ResNet v1.5) a block that downsamples puts its stride on the 3x3 conv, and its shortcut is
`downsample` = Sequential(1x1 strided conv, BatchNorm). Output: 2048 channels at stride 32. So torchvision's
ImageNet `resnet50` state dict loads strictly once its `fc` is dropped.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from model.nets.backbone import CNNBackbone, load_state_dict_strictly, read_state_dict, torchvision_init

# (bottleneck width, blocks, first stride) of layer1 ... layer4.
_LAYERS = ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2))
_EXPANSION = 4


class Bottleneck(nn.Module):
    """1x1 reduce -> 3x3 (strided) -> 1x1 expand, plus the identity or a projection shortcut; ReLU after the sum."""

    def __init__(self, inplanes: int, width: int, stride: int):
        super().__init__()
        planes = width * _EXPANSION
        self.conv1 = nn.Conv2d(inplanes, width, kernel_size=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, planes, kernel_size=1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, kernel_size=1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


def _layer(inplanes: int, width: int, blocks: int, stride: int) -> nn.Sequential:
    first = Bottleneck(inplanes, width, stride)
    rest = [Bottleneck(width * _EXPANSION, width, 1) for _ in range(blocks - 1)]
    return nn.Sequential(first, *rest)


class ResNet50Features(CNNBackbone):
    """ResNet-50 up to layer4; forward_features -> B x 2048 x H/32 x W/32."""

    def __init__(self):
        super().__init__()
        self.out_channels = 512 * _EXPANSION
        self.feature_stride = 32
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        layers = []
        inplanes = 64
        for width, blocks, stride in _LAYERS:
            layers.append(_layer(inplanes, width, blocks, stride))
            inplanes = width * _EXPANSION
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        torchvision_init(self)

    @torch.jit.export
    def forward_features(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def load_resnet50_weights(model: ResNet50Features, path: str | Path) -> None:
    """Strictly load torchvision-layout ResNet-50 weights; the classifier `fc.*` is dropped.

    Every key of the trunk (convs, BatchNorm affine parameters, running statistics and num_batches_tracked) must
    be present with the right shape; anything else raises VxpError naming the file and the keys. The one exception
    is `num_batches_tracked`, which files saved before PyTorch 0.4.1 (torchvision's original ImageNet weights) lack:
    a missing one is set to 0, as BatchNorm's own loader does for such files; it has no effect on the outputs.
    """
    state = {k: v for k, v in read_state_dict(path, "ResNet-50").items() if k.split(".")[0] != "fc"}
    for key, value in model.state_dict().items():
        if key.endswith(".num_batches_tracked") and key not in state:
            state[key] = torch.zeros_like(value)
    load_state_dict_strictly(model, state, str(path))
