"""Voxel Feature Encoding (VoxelNet's VFE, in mmdet3d's HardVFE form with the voxel centre offset).

Per point the input is (x, y, z, x - x_c, y - y_c, z - z_c), with (x_c, y_c, z_c) the centre of its voxel
(c * voxel_size + voxel_size / 2 + range_min). Each layer is Linear -> BatchNorm1d(eps 1e-3, momentum 0.01) -> ReLU;
every layer but the last concatenates the per-voxel max of its output to each point (6 -> 16 | 32 -> 64 | 128 ->
128 for the paper), and the last layer's max over the voxel's points is the voxel feature.

Padded points are masked out exactly: the layers run on the real points only (packed K x C, K = sum of
num_points), so padding changes neither the BatchNorm statistics nor the per-voxel max.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.errors import VxpError
from model.nets.voxelize import PAPER_VOXEL_CONFIG, VoxelConfig

BN_EPS = 1e-3  # the BatchNorm settings of VFE and the sparse convolutions (docs/reference.md#voxel-branch)
BN_MOMENTUM = 0.01


class VFELayer(nn.Module):
    """Linear + BN + ReLU on the points of all voxels; optionally concatenates the per-voxel max."""

    def __init__(self, in_channels: int, out_channels: int, concat_max: bool):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)  # BN's shift makes a bias redundant
        self.norm = nn.BatchNorm1d(out_channels, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.concat_max = concat_max

    def forward(self, points: Tensor, voxel: Tensor, num_voxels: int) -> Tensor:
        """points K x C_in, voxel K (voxel id of each point) -> K x 2C_out (concat_max) or num_voxels x C_out."""
        x = torch.relu(self.norm(self.linear(points)))
        pooled = _voxel_max(x, voxel, num_voxels)
        if self.concat_max:
            return torch.cat([x, pooled.index_select(0, voxel)], dim=1)
        return pooled


class VFE(nn.Module):
    """Voxels T x M x C (x, y, z first), num_points T, coords T x 3|4 ((batch,) z, y, x) -> T x channels[-1]."""

    def __init__(self, config: VoxelConfig = PAPER_VOXEL_CONFIG, channels: tuple[int, ...] = (16, 64, 128)):
        super().__init__()
        if len(channels) < 1 or any(c < 1 for c in channels):
            raise VxpError(f"VFE: channels must be positive widths, got {channels!r}")
        self.voxel_size: list[float] = [float(v) for v in config.voxel_size]
        self.range_min: list[float] = [float(v) for v in config.range_min]
        layers: list[nn.Module] = []
        width = 6  # xyz + offset to the voxel centre
        for i, out in enumerate(channels):
            last = i == len(channels) - 1
            layers.append(VFELayer(width, out, concat_max=not last))
            width = out if last else 2 * out
        self.layers = nn.ModuleList(layers)
        self.out_channels = int(channels[-1])

    def forward(self, voxels: Tensor, num_points: Tensor, coords: Tensor) -> Tensor:
        if (voxels.dim() != 3 or voxels.size(2) < 3 or num_points.size(0) != voxels.size(0)
                or coords.size(0) != voxels.size(0)):
            raise VxpError("VFE: expected voxels T x M x C (C >= 3), num_points T and coords T x 3|4")
        num_voxels = voxels.size(0)
        if num_voxels == 0:  # an empty cloud: defined (no voxel features) rather than a BatchNorm error
            return voxels.new_zeros((0, self.out_channels))
        real = torch.arange(voxels.size(1), device=voxels.device).unsqueeze(0) < num_points.unsqueeze(1)
        xyz = voxels[:, :, :3][real]  # K x 3, voxel-major, points in slot order
        voxel = torch.arange(num_voxels, device=voxels.device).repeat_interleave(num_points)
        features = torch.cat([xyz, xyz - self._voxel_centres(coords, xyz.dtype).index_select(0, voxel)], dim=1)
        for layer in self.layers:
            features = layer(features, voxel, num_voxels)
        return features

    def _voxel_centres(self, coords: Tensor, dtype: torch.dtype) -> Tensor:
        """Metric (x, y, z) centre of each voxel from its (z, y, x) index (the last three columns of coords)."""
        zyx = coords[:, -3:].to(dtype)
        size = torch.tensor(self.voxel_size, dtype=dtype, device=coords.device)
        low = torch.tensor(self.range_min, dtype=dtype, device=coords.device)
        return zyx.flip(1) * size + size / 2 + low


def _voxel_max(x: Tensor, voxel: Tensor, num_voxels: int) -> Tensor:
    """Max over the points of each voxel; x >= 0 (post-ReLU), so starting from zeros changes nothing."""
    out = x.new_zeros((num_voxels, x.size(1)))
    return out.scatter_reduce(0, voxel.unsqueeze(1).expand(-1, x.size(1)), x, reduce="amax", include_self=True)
