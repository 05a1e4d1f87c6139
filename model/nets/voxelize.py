"""Voxelisation of a LiDAR scan (VoxelNet, Zhou and Tuzel 2018; VXP paper, "Voxel Feature Encoding").

A cloud P (N x C, C >= 3, x y z first) becomes V = {v_i in R^(M x C), c_i in Z^3}, i = 1..T: the points of each
non-empty voxel, zero padded to M, and the voxel's integer coordinate. The paper's values are the defaults:
range x [0, 44], y [-22, 22], z [-4, 18] m, voxel size [0.4, 0.4, 0.2] m (a 110^3 grid), M = 35, T <= 10,000.

Deterministic rule (the one of mmdet3d's hard voxelisation, so that the same input always gives the same output):
- points with a non-finite value in any column, or outside the range, are dropped; a point belongs to voxel
  floor((p - range_min) / voxel_size), so each axis range is half-open [min, max);
- voxels are numbered in order of first appearance in the input; points of a voxel keep their input order;
- points beyond the M-th of a voxel and voxels beyond the T-th are dropped.
Everything is tensor ops (no Python loop over points), so the module compiles with torch.jit.script.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from model.errors import VxpError


@dataclass(frozen=True)
class VoxelConfig:
    """Range crop and voxel grid of the voxel branch (paper, "Point Cloud Network Training")."""

    range_min: tuple[float, float, float] = (0.0, -22.0, -4.0)  # x, y, z in metres, LiDAR frame
    range_max: tuple[float, float, float] = (44.0, 22.0, 18.0)
    voxel_size: tuple[float, float, float] = (0.4, 0.4, 0.2)
    max_points: int = 35  # M
    max_voxels: int = 10000  # T

    def __post_init__(self) -> None:
        for name in ("range_min", "range_max", "voxel_size"):
            if len(getattr(self, name)) != 3:
                raise VxpError(f"VoxelConfig.{name} must have 3 values (x, y, z), got {getattr(self, name)!r}")
        if any(s <= 0 for s in self.voxel_size):
            raise VxpError(f"VoxelConfig.voxel_size must be positive, got {self.voxel_size!r}")
        if any(hi <= lo for lo, hi in zip(self.range_min, self.range_max)):
            raise VxpError(f"VoxelConfig: range_max {self.range_max!r} must exceed range_min {self.range_min!r}")
        if self.max_points < 1 or self.max_voxels < 1:
            raise VxpError("VoxelConfig.max_points and max_voxels must be at least 1")

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Voxels along x, y, z (110, 110, 110 for the paper's values)."""
        return tuple(  # type: ignore[return-value]
            round((hi - lo) / s) for lo, hi, s in zip(self.range_min, self.range_max, self.voxel_size)
        )

    @property
    def spatial_shape(self) -> list[int]:
        """The grid in index order (z, y, x), as sparse tensors use it."""
        nx, ny, nz = self.grid_size
        return [nz, ny, nx]


PAPER_VOXEL_CONFIG = VoxelConfig()  # the default of the voxel branch's modules (a frozen, shared value)


class Voxelizer(nn.Module):
    """Point cloud(s) -> voxels T x M x C, num_points T, coords T x 3 (z, y, x) or T x 4 (batch, z, y, x)."""

    def __init__(self, config: VoxelConfig = PAPER_VOXEL_CONFIG):
        super().__init__()
        self.range_min: list[float] = [float(v) for v in config.range_min]
        self.voxel_size: list[float] = [float(v) for v in config.voxel_size]
        self.grid_size: list[int] = [int(v) for v in config.grid_size]
        self.max_points = int(config.max_points)
        self.max_voxels = int(config.max_voxels)

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One cloud N x C (C >= 3) -> (voxels T x M x C, num_points T int64, coords T x 3 int64 (z, y, x))."""
        if points.dim() != 2 or points.size(1) < 3:
            raise VxpError("voxelize: points must be N x C with C >= 3 (x, y, z first), got shape " + str(points.shape))
        if not points.is_floating_point():
            raise VxpError("voxelize: points must be floating point, got " + str(points.dtype))
        size = torch.tensor(self.voxel_size, dtype=points.dtype, device=points.device)
        low = torch.tensor(self.range_min, dtype=points.dtype, device=points.device)
        grid = torch.tensor(self.grid_size, dtype=torch.long, device=points.device)

        finite = torch.isfinite(points).all(dim=1)
        points = points[finite]
        scaled = (points[:, :3] - low) / size  # in voxel units; cropped before the cast so huge values cannot overflow
        inside = ((scaled >= 0) & (scaled < grid.to(scaled.dtype))).all(dim=1)
        points = points[inside]
        cell = torch.floor(scaled[inside]).long()  # x, y, z voxel index per point
        key = (cell[:, 2] * grid[1] + cell[:, 1]) * grid[0] + cell[:, 0]  # linear (z, y, x) key

        voxel = _first_appearance_ids(key)
        slot = _rank_within_group(voxel)
        kept = (voxel < self.max_voxels) & (slot < self.max_points)
        points, cell, voxel, slot = points[kept], cell[kept], voxel[kept], slot[kept]

        num_voxels = int(voxel.max().item()) + 1 if voxel.numel() > 0 else 0
        voxels = points.new_zeros((num_voxels, self.max_points, points.size(1)))
        voxels[voxel, slot] = points
        num_points = torch.bincount(voxel, minlength=num_voxels)
        coords = torch.zeros((num_voxels, 3), dtype=torch.long, device=points.device)
        coords[voxel] = cell.flip(1)  # every point of a voxel writes the same (z, y, x)
        return voxels, num_points, coords

    @torch.jit.export
    def batch(self, clouds: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """A list of clouds -> voxels concatenated in list order, num_points, coords T x 4 (batch, z, y, x)."""
        if len(clouds) == 0:
            raise VxpError("voxelize: the batch holds no point cloud")
        all_voxels: list[Tensor] = []
        all_counts: list[Tensor] = []
        all_coords: list[Tensor] = []
        for b, cloud in enumerate(clouds):
            voxels, num_points, coords = self.forward(cloud)
            column = torch.full((coords.size(0), 1), b, dtype=torch.long, device=coords.device)
            all_voxels.append(voxels)
            all_counts.append(num_points)
            all_coords.append(torch.cat([column, coords], dim=1))
        return torch.cat(all_voxels), torch.cat(all_counts), torch.cat(all_coords)


def _first_appearance_ids(key: Tensor) -> Tensor:
    """Per element, the rank of its key among the distinct keys ordered by first appearance (0, 1, ...)."""
    if key.numel() == 0:
        return key.clone()
    unique, inverse = torch.unique(key, sorted=True, return_inverse=True)
    position = torch.arange(key.numel(), device=key.device)
    first = torch.full_like(unique, key.numel()).scatter_reduce(0, inverse, position, reduce="amin")
    rank = torch.empty_like(first)
    rank[torch.argsort(first)] = torch.arange(first.numel(), device=key.device)
    return rank[inverse]


def _rank_within_group(group: Tensor) -> Tensor:
    """Per element, how many earlier elements share its group id (its slot in input order)."""
    if group.numel() == 0:
        return group.clone()
    ordered, order = torch.sort(group, stable=True)
    counts = torch.bincount(ordered)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.empty_like(group)
    slot[order] = torch.arange(group.numel(), device=group.device) - starts[ordered]
    return slot


def as_cloud_list(clouds: Tensor | list[Tensor]) -> list[Tensor]:
    """The networks' input: one cloud or a list -> a list of N x 3 float32 (x, y, z; the VFE uses coordinates only)."""
    batch = [clouds] if isinstance(clouds, Tensor) else clouds
    if len(batch) == 0:
        raise VxpError("cloud network: expected at least one point cloud")
    out: list[Tensor] = []
    for cloud in batch:
        if cloud.dim() != 2 or (cloud.size(1) != 3 and cloud.size(1) != 4):
            raise VxpError("cloud network: a point cloud must be N x 3 or N x 4, got shape " + str(cloud.shape))
        out.append(cloud[:, :3].to(torch.float32))
    return out
