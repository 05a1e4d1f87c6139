"""What the image backbones share: the local-map interface the image network reads (forward_features, stride),
torchvision's initialisation for training from scratch, and strict loading of pretrained weights from a local
file (nothing can be downloaded here). MobileNetV2, VGG16 and ResNet-50 use all three; the ViT the loading.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from model.errors import VxpError


class CNNBackbone(nn.Module):
    """A convolutional trunk: subclasses set `out_channels` and `feature_stride` and define forward_features
    (B x 3 x H x W -> B x out_channels x H/stride x W/stride), marked @torch.jit.export."""

    @property
    def stride(self) -> int:
        """Input pixels per local-map cell."""
        return self.feature_stride

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_features(x)


def torchvision_init(module: nn.Module) -> None:
    """torchvision's initialisation of its CNNs: convolutions Kaiming-normal (fan out, ReLU gain) with zero bias,
    BatchNorm weight 1 and bias 0."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def read_checkpoint(path: str | Path, what: str) -> Any:
    """The object a local weights file holds; VxpError (naming the file) if it is absent or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise VxpError(f"{path}: {what} weights not found (they cannot be downloaded here; pass a local file)")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)  # the weights files are old-style pickles
    except Exception as err:  # noqa: BLE001 - unpickling a corrupt file can raise any type (pickle, zip, EOF, ...)
        raise VxpError(f"{path}: cannot read checkpoint: {err}") from None


def read_state_dict(path: str | Path, what: str) -> dict[str, Tensor]:
    """A plain state dict of tensors from a local file; VxpError (naming the file) otherwise."""
    state = read_checkpoint(path, what)
    if not isinstance(state, dict):
        raise VxpError(f"{path}: not a state dict")
    not_tensors = sorted(str(k) for k, v in state.items() if not isinstance(v, Tensor))
    if not_tensors:
        raise VxpError(f"{path}: not a state dict of tensors: {', '.join(not_tensors)}")
    return state


def load_state_dict_strictly(model: nn.Module, state: Mapping[str, Tensor], source: str) -> None:
    """Load every key or none: raise VxpError listing missing keys, unexpected keys and wrong shapes."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [
        f"{k} (checkpoint {tuple(state[k].shape)}, model {tuple(expected[k].shape)})"
        for k in sorted(set(expected) & set(state))
        if state[k].shape != expected[k].shape
    ]
    if missing or unexpected or wrong:
        parts = [f"{name}: {', '.join(keys)}" for name, keys in
                 (("missing keys", missing), ("unexpected keys", unexpected), ("wrong shapes", wrong)) if keys]
        raise VxpError(f"{source}: checkpoint does not match the model; " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
