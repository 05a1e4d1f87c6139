"""The point-cloud student of Cattaneo et al. ("Global visual localization in LiDAR-maps through shared 2D-3D
embedding space", ICRA 2020), as the VXP authors re-implemented it for their comparison:

    points -> voxels (0.75 m, x [0, 50], y and z [-25, 25]) -> VFE (32, 128) -> sparse 3D encoder (this project's
    VoxelNetwork stack) -> dense volume collapsed along x (forward) into a front view (channels x depth become
    channels) -> 1x1 conv -> ASPP (rates 6 / 12 / 18, DeepLabv3) -> NetVLAD (64 clusters) -> Linear -> 256
It regresses its teacher's (the image network's) global descriptor with Smooth L1 (model/train/global_stage.py);
no camera model enters the network. It compiles with torch.jit.script, as VXP's cloud network does, so that the
exported `cloud_encoder.pt` maps raw points to a descriptor.
"""

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from model.errors import VxpError
from model.nets.netvlad import NetVLAD
from model.nets.sparse_conv import SparseTensor, densify, with_features
from model.nets.voxel_network import VoxelNetwork, VoxelNetworkConfig
from model.nets.voxelize import VoxelConfig, Voxelizer, as_cloud_list


@dataclass(frozen=True)
class CattaneoNetworkConfig:
    voxel: VoxelConfig = field(default_factory=lambda: VoxelConfig(
        range_min=(0.0, -25.0, -25.0), range_max=(50.0, 25.0, 25.0), voxel_size=(0.75, 0.75, 0.75)))
    network: VoxelNetworkConfig = field(default_factory=lambda: VoxelNetworkConfig(
        vfe_channels=(32, 128), conv_input=16, encoder1=(16,), encoder2=(32, 64), encoder3=(64, 64), out_channels=64))
    front_channels: int = 128  # the collapsed front view after its 1x1 conv
    aspp_rates: tuple[int, ...] = (6, 12, 18)
    aspp_channels: int = 128
    clusters: int = 64
    descriptor_dim: int = 256

    def __post_init__(self) -> None:
        if min(self.front_channels, self.aspp_channels, self.clusters, self.descriptor_dim) < 1:
            raise VxpError(f"cattaneo network: every width must be positive, got {self}")
        if not self.aspp_rates or min(self.aspp_rates) < 1:
            raise VxpError(f"cattaneo network: aspp_rates must be positive dilations, got {self.aspp_rates!r}")


def _conv_bn_relu(in_channels: int, out_channels: int, kernel: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel, padding=dilation * (kernel // 2), dilation=dilation, bias=False),
        nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (DeepLabv3): a 1x1 branch, one 3x3 branch per dilation rate and an image
    pooling branch, concatenated and fused by a 1x1 conv."""

    def __init__(self, in_channels: int, out_channels: int, rates: tuple[int, ...]):
        super().__init__()
        dilated = [_conv_bn_relu(in_channels, out_channels, 3, r) for r in rates]
        self.branches = nn.ModuleList([_conv_bn_relu(in_channels, out_channels), *dilated])
        self.pooled = _conv_bn_relu(in_channels, out_channels)
        self.fuse = _conv_bn_relu(out_channels * (len(rates) + 2), out_channels)

    def forward(self, x: Tensor) -> Tensor:
        outs = [branch(x) for branch in self.branches]
        outs.append(self.pooled(x.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, x.size(2), x.size(3)))
        return self.fuse(torch.cat(outs, dim=1))


def front_view(volume: Tensor) -> Tensor:
    """B x C x Z x Y x X (the sparse grid's index order) -> B x (C * X) x Z x Y, seen from the sensor: rows from the
    top (high z first), columns from the left (+y first), the cells along x (forward) stacked as channels,
    channel c * X + x."""
    b, c, z, y, x = volume.shape
    return volume.flip([2, 3]).permute(0, 1, 4, 2, 3).reshape(b, c * x, z, y)


class CattaneoNetwork(nn.Module):
    def __init__(self, config: CattaneoNetworkConfig = CattaneoNetworkConfig(), sparse_backend: str = "torch"):
        super().__init__()
        self.voxelizer = Voxelizer(config.voxel)
        self.voxel_network = VoxelNetwork(config.voxel, config.network, sparse_backend)
        depth = self.voxel_network.output_shape[2]  # output cells along x, collapsed into channels
        self.front = _conv_bn_relu(config.network.out_channels * depth, config.front_channels)
        self.aspp = ASPP(config.front_channels, config.aspp_channels, tuple(config.aspp_rates))
        self.netvlad = NetVLAD(config.aspp_channels, config.clusters)
        self.head = nn.Linear(self.netvlad.out_dim, config.descriptor_dim)

    def voxelize(self, clouds: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """The voxeliser alone, as VXP's CloudNetwork.voxelize (the training pipeline runs it ahead of the step)."""
        return self.voxelizer.batch(as_cloud_list(clouds))

    def encode_voxels(self, voxels: Tensor, num_points: Tensor, coords: Tensor, batch_size: int) -> SparseTensor:
        """The sparse encoder's output from the voxeliser's output (on the network's device), fp32 features."""
        x = self.voxel_network(voxels, num_points, coords, batch_size)
        return with_features(x, x.features.float())

    @torch.jit.export
    def describe_encoded(self, encoded: SparseTensor, batch_size: int) -> Tensor:
        """The encoder's output (of batch_size clouds) -> batch_size x descriptor_dim."""
        return self.head(self.netvlad(self.aspp(self.front(front_view(densify(encoded))))))

    def forward(self, clouds: Tensor | list[Tensor]) -> Tensor:
        """B x descriptor_dim global descriptors (B = 1 for a single cloud)."""
        batch = as_cloud_list(clouds)
        voxels, num_points, coords = self.voxelizer.batch(batch)
        return self.describe_encoded(self.encode_voxels(voxels, num_points, coords, len(batch)), len(batch))
