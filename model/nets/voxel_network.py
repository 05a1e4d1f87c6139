"""The 3D network of the VXP student: VFE, then the sparse convolution stack of
docs/reference.md#sparse-convolution-table.

    conv_input  submanifold 128 -> 16               grid 110
    encoder1    submanifold 16 -> 16                grid 110
    encoder2    sparse conv 16 -> 32, stride 2      110 -> 55, then submanifold 32 -> 64 -> 64
    encoder3    sparse conv 64 -> 128, stride 1     55, then submanifold 128 -> 256 -> 256
    conv_out    sparse conv 256 -> 384, stride 2    55 -> 28
Every layer is conv (kernel 3, padding 1, no bias: BatchNorm follows) -> BatchNorm1d(eps 1e-3, momentum 0.01) ->
ReLU on the active features, so V_out (paper eq. 2) is a sparse 28^3 grid of non-negative D-dim descriptors.
Submanifold layers on the same sites share one rulebook. The widths are configurable so that a CPU preset can
shrink the stack (and set D to its image network's channels); the defaults are the paper's.
The sparse convolutions run on this project's plain-PyTorch layers (the default; they script for export) or on
spconv (`sparse_backend`, model/nets/spconv_backend.py), with the same parameters.
"""

import itertools
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn

from model.errors import VxpError
from model.nets import spconv_backend
from model.nets.sparse_conv import (
    Rulebook,
    SparseConv3d,
    SparseTensor,
    SubMConv3d,
    sparse_conv_output_shape,
    submanifold_rulebook,
    with_features,
)
from model.nets.vfe import BN_EPS, BN_MOMENTUM, VFE
from model.nets.voxelize import PAPER_VOXEL_CONFIG, VoxelConfig

KERNEL = 3


@dataclass(frozen=True)
class VoxelNetworkConfig:
    """Channel widths of the 3D network (the defaults: docs/reference.md#sparse-convolution-table)."""

    vfe_channels: tuple[int, ...] = (16, 64, 128)  # per VFE layer; all but the last double by the concatenated max
    conv_input: int = 16
    encoder1: tuple[int, ...] = (16,)  # submanifold
    encoder2: tuple[int, ...] = (32, 64, 64)  # sparse conv stride 2, then submanifold
    encoder3: tuple[int, ...] = (128, 256, 256)  # sparse conv stride 1, then submanifold
    out_channels: int = 384  # D: the channels of the image network's local feature map

    def __post_init__(self) -> None:
        widths = (*self.vfe_channels, self.conv_input, *self.encoder1, *self.encoder2, *self.encoder3,
                  self.out_channels)
        if any(not isinstance(w, int) or w < 1 for w in widths):
            raise VxpError(f"VoxelNetworkConfig: every width must be a positive integer, got {self}")
        if not self.vfe_channels or not self.encoder1 or not self.encoder2 or not self.encoder3:
            raise VxpError("VoxelNetworkConfig: vfe_channels and every encoder need at least one width")


class SubmanifoldRulebook(nn.Module):
    """The rulebook a stage's submanifold layers share (a module, so that a backend can bring its own: spconv's
    is an SpconvRulebook, which SubMBlock passes on as it is; TorchScript sees the torch backend only)."""

    def __init__(self, kernel_size: int):
        super().__init__()
        self.kernel_size = kernel_size

    def forward(self, x: SparseTensor) -> Rulebook:
        return submanifold_rulebook(x.indices, x.spatial_shape, self.kernel_size)


SPARSE_BACKENDS = ("torch", "spconv")


class SparseLayers(NamedTuple):
    """One backend's layer classes: the convolutions (same constructors and parameters) and the stage rulebook."""

    subm: type
    conv: type
    rulebook: type


def sparse_layers(backend: str) -> SparseLayers:
    """torch: model/nets/sparse_conv.py (exports to TorchScript); spconv: model/nets/spconv_backend.py."""
    if backend == "torch":
        return SparseLayers(SubMConv3d, SparseConv3d, SubmanifoldRulebook)
    if backend == "spconv":
        spconv_backend.import_spconv()  # a missing package fails here, before any layer is built
        return SparseLayers(spconv_backend.SubMConv3d, spconv_backend.SparseConv3d, spconv_backend.SubmanifoldRulebook)
    raise VxpError(f"sparse_backend must be one of {', '.join(SPARSE_BACKENDS)}, got {backend!r}")


class SubMBlock(nn.Module):
    """Submanifold conv -> BN -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, layers: SparseLayers):
        super().__init__()
        self.conv = layers.subm(in_channels, out_channels, KERNEL, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=BN_EPS, momentum=BN_MOMENTUM)

    def forward(self, x: SparseTensor, rulebook: Rulebook) -> SparseTensor:
        y = self.conv(x, rulebook)
        return with_features(y, torch.relu(self.norm(y.features)))


class SparseConvBlock(nn.Module):
    """Regular sparse conv (stride s, padding 1) -> BN -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, layers: SparseLayers):
        super().__init__()
        self.conv = layers.conv(in_channels, out_channels, KERNEL, stride=stride, padding=1, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=BN_EPS, momentum=BN_MOMENTUM)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv(x)
        return with_features(y, torch.relu(self.norm(y.features)))


class SubMStage(nn.Module):
    """Submanifold blocks on one set of sites, sharing the rulebook."""

    def __init__(self, in_channels: int, channels: tuple[int, ...], layers: SparseLayers):
        super().__init__()
        widths = (in_channels, *channels)
        self.rulebook = layers.rulebook(KERNEL)
        self.blocks = nn.ModuleList([SubMBlock(a, b, layers) for a, b in itertools.pairwise(widths)])

    def forward(self, x: SparseTensor) -> SparseTensor:
        rulebook = self.rulebook(x)
        for block in self.blocks:
            x = block(x, rulebook)
        return x


class VoxelNetwork(nn.Module):
    """Voxels (from the Voxelizer, coords T x 4 with a batch column) -> V_out: sparse 28^3 grid, D channels."""

    def __init__(self, voxel: VoxelConfig = PAPER_VOXEL_CONFIG, config: VoxelNetworkConfig = VoxelNetworkConfig(),
                 sparse_backend: str = "torch"):
        """sparse_backend: who runs the sparse convolutions (SPARSE_BACKENDS); the parameters are the same."""
        super().__init__()
        layers = sparse_layers(sparse_backend)
        self.sparse_backend = sparse_backend
        self.input_shape: list[int] = voxel.spatial_shape
        self.vfe = VFE(voxel, config.vfe_channels)
        self.conv_input = SubMStage(config.vfe_channels[-1], (config.conv_input,), layers)
        self.encoder1 = SubMStage(config.conv_input, config.encoder1, layers)
        self.encoder2_down = SparseConvBlock(config.encoder1[-1], config.encoder2[0], stride=2, layers=layers)
        self.encoder2 = SubMStage(config.encoder2[0], config.encoder2[1:], layers)
        self.encoder3_down = SparseConvBlock(config.encoder2[-1], config.encoder3[0], stride=1, layers=layers)
        self.encoder3 = SubMStage(config.encoder3[0], config.encoder3[1:], layers)
        self.conv_out = SparseConvBlock(config.encoder3[-1], config.out_channels, stride=2, layers=layers)
        self.out_channels = config.out_channels
        self.output_shape: list[int] = self._output_shape(self.input_shape)

    @staticmethod
    def _output_shape(shape: list[int]) -> list[int]:
        for stride in (2, 1, 2):  # encoder2, encoder3, conv_out
            shape = sparse_conv_output_shape(shape, KERNEL, stride, 1)
        return shape

    def forward(self, voxels: Tensor, num_points: Tensor, coords: Tensor, batch_size: int) -> SparseTensor:
        if coords.dim() != 2 or coords.size(1) != 4:
            raise VxpError("VoxelNetwork: coords must be T x 4 (batch, z, y, x); use Voxelizer.batch")
        x = SparseTensor(self.vfe(voxels, num_points, coords), coords, self.input_shape, batch_size)
        x = self.encoder1(self.conv_input(x))
        x = self.encoder2(self.encoder2_down(x))
        x = self.encoder3(self.encoder3_down(x))
        return self.conv_out(x)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
