"""MobileNetV2 (Sandler et al. 2018) feature extractor with torchvision's `features.*` module names.

The only real pretrained image backbone available offline is torchvision's ImageNet-1k MobileNetV2
(`model/nets/weights/`, with its SOURCE.md). Like the paper's VGG16/ResNet18 backbone ablation, VXP can use a
truncated CNN as the image encoder: `features[:7]` gives a 32-channel map at stride 8, `features[:14]` a
96-channel map at stride 16. The names follow the checkpoint's layout (each inverted residual is one flat
`conv` Sequential), so its weights load strictly.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from model.errors import VxpError
from model.nets.backbone import CNNBackbone, load_state_dict_strictly, read_state_dict, torchvision_init

# (expansion t, output channels c, repeats n, first stride s): Table 2 of the MobileNetV2 paper.
_INVERTED_RESIDUAL_SETTING = (
    (1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1),
)
# Package data, so an installed package has it too.
IMAGENET_WEIGHTS = Path(__file__).resolve().parent / "weights" / "mobilenetv2_imagenet.pt"
# stride -> number of `features` modules kept, and the channels they end with.
TRUNCATION = {8: (7, 32), 16: (14, 96)}


def _conv_bn_relu(inp: int, oup: int, kernel: int, stride: int, groups: int = 1) -> list[nn.Module]:
    conv = nn.Conv2d(inp, oup, kernel, stride, kernel // 2, groups=groups, bias=False)
    return [conv, nn.BatchNorm2d(oup), nn.ReLU6(inplace=True)]


class InvertedResidual(nn.Module):
    """1x1 expansion -> 3x3 depthwise -> linear 1x1 projection; identity shortcut when shapes allow."""

    def __init__(self, inp: int, oup: int, stride: int, expand_ratio: int):
        super().__init__()
        hidden = inp * expand_ratio
        self.use_res_connect = stride == 1 and inp == oup
        expand = _conv_bn_relu(inp, hidden, 1, 1) if expand_ratio != 1 else []
        self.conv = nn.Sequential(
            *expand,
            *_conv_bn_relu(hidden, hidden, 3, stride, groups=hidden),
            nn.Conv2d(hidden, oup, 1, 1, 0, bias=False),
            nn.BatchNorm2d(oup),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv(x) if self.use_res_connect else self.conv(x)


def _features() -> list[nn.Module]:
    """All 19 modules of torchvision's `features` (stem, 17 inverted residuals, 1x1 conv to 1280)."""
    layers: list[nn.Module] = [nn.Sequential(*_conv_bn_relu(3, 32, 3, 2))]
    inp = 32
    for t, c, n, s in _INVERTED_RESIDUAL_SETTING:
        for i in range(n):
            layers.append(InvertedResidual(inp, c, s if i == 0 else 1, t))
            inp = c
    layers.append(nn.Sequential(*_conv_bn_relu(inp, 1280, 1, 1)))
    return layers


class MobileNetV2Features(CNNBackbone):
    """MobileNetV2 cut at stride 8 (32 channels) or 16 (96 channels); forward_features -> B x C x H/s x W/s."""

    def __init__(self, stride: int = 8):
        super().__init__()
        if stride not in TRUNCATION:
            raise VxpError(f"MobileNetV2 feature stride must be one of {sorted(TRUNCATION)}, got {stride}")
        keep, self.out_channels = TRUNCATION[stride]
        self.feature_stride = stride
        self.features = nn.Sequential(*_features()[:keep])
        torchvision_init(self)

    @torch.jit.export
    def forward_features(self, x: Tensor) -> Tensor:
        return self.features(x)


def load_imagenet_weights(model: MobileNetV2Features, path: str | Path) -> None:
    """Strictly load torchvision-layout MobileNetV2 `features.*` weights; blocks past the cut are dropped.

    Every key of the kept blocks must be present with the right shape; anything else raises VxpError.
    """
    state = read_state_dict(path, "MobileNetV2")
    keep = len(model.features)

    def past_cut(key: str) -> bool:
        parts = key.split(".")
        return len(parts) > 1 and parts[0] == "features" and parts[1].isdigit() and int(parts[1]) >= keep

    load_state_dict_strictly(model, {k: v for k, v in state.items() if not past_cut(k)}, str(path))
