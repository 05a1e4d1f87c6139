"""Voxel-Pixel projection (VXP paper eq. 3) and its orthographic ablation, Ortho-VXP.

Voxel-Pixel projection: an output voxel index c (of V_out, grid 28^3) goes to LiDAR metres
    p = c * v_out + v_out / 2 + range_min,    v_out = input voxel size * input grid / output grid  (0.4 * 110 / 28 ...)
then to the camera frame by the 4 x 4 LiDAR-to-camera extrinsic, then through the pinhole model with NORMALISED
intrinsics scaled to the feature map (fx * w, fy * h, cx * w, cy * h), so any h x w map works. A voxel is kept when
its depth is positive and it lands inside the map; its pixel is the integer (floor) of its projection.

The camera model is a buffer (baked into a scripted export); `forward` also takes per-sample extrinsics and
intrinsics for datasets with several cameras.

Ortho-VXP (paper, "Voxel-Pixel Projection Module Analysis"): V_out is densified (empty voxels are zero) and
projected orthographically along the LiDAR forward axis x, i.e. max-pooled over x into a 28 (z) x 28 (y) front
view, oriented like the image (row 0 = highest z, column 0 = largest y, since y points left), and sampled with
nearest neighbour onto the h x w map: pixel (v, u) reads cell z = Z-1 - floor(v Z / h), y = Y-1 - floor(u Y / w).
Only pixels whose column holds an active voxel are kept; their depth is the x (metres) of the nearest such voxel.
The max is taken with a scatter over the active voxels, which equals densify-then-max without the dense grid.
"""

from typing import NamedTuple

import torch
from torch import Tensor, nn

from model.data.format import Calibration
from model.errors import VxpError
from model.nets.sparse_conv import SparseTensor
from model.nets.voxelize import VoxelConfig

MIN_DEPTH = 1e-6  # the same "positive depth" as Calibration.project


class VoxelPixels(NamedTuple):
    """Where each kept voxel lands: feature-map pixel (batch, v, u), its depth (m) and its row in V_out."""

    batch: Tensor
    v: Tensor
    u: Tensor
    depth: Tensor
    voxel: Tensor


class PixelFeatures(NamedTuple):
    """Projected voxel feature map M_V as a list of (feature, pixel, depth) entries."""

    features: Tensor  # K x D
    batch: Tensor  # K int64
    v: Tensor  # K int64, row in the h x w map
    u: Tensor  # K int64, column
    depth: Tensor  # K metres (camera z, or x for Ortho-VXP)


def output_voxel_size(voxel: VoxelConfig, output_shape: list[int]) -> list[float]:
    """v_out per axis (x, y, z): the input voxel size times input grid / output grid (0.4 * 110 / 28 for x)."""
    grid = voxel.grid_size
    out_xyz = [output_shape[2], output_shape[1], output_shape[0]]
    return [float(s * g / o) for s, g, o in zip(voxel.voxel_size, grid, out_xyz)]


class _VoxelGridMetrics(nn.Module):
    def __init__(self, voxel: VoxelConfig, output_shape: list[int]):
        super().__init__()
        if len(output_shape) != 3 or min(output_shape) < 1:
            raise VxpError(f"projection: output grid must be [D, H, W], got {output_shape}")
        self.output_shape: list[int] = [int(s) for s in output_shape]
        self.out_voxel_size: list[float] = output_voxel_size(voxel, output_shape)
        self.range_min: list[float] = [float(v) for v in voxel.range_min]
        self.min_depth = MIN_DEPTH

    def voxel_centres(self, indices: Tensor) -> Tensor:
        """K x 4 (batch, z, y, x) output indices -> K x 3 LiDAR (x, y, z) metres (eq. 3, inner term)."""
        size = torch.tensor(self.out_voxel_size, device=indices.device)
        low = torch.tensor(self.range_min, device=indices.device)
        return indices[:, 1:].flip(1).to(torch.float32) * size + size / 2 + low


class VoxelPixelProjection(_VoxelGridMetrics):
    """Perspective projection of V_out onto an h x w feature map through a pinhole camera."""

    def __init__(self, calibration: Calibration, voxel: VoxelConfig, output_shape: list[int]):
        super().__init__(voxel, output_shape)
        self.register_buffer("lidar_to_camera", torch.tensor(calibration.lidar_to_camera, dtype=torch.float32))
        intrinsics = [calibration.fx, calibration.fy, calibration.cx, calibration.cy]
        self.register_buffer("intrinsics", torch.tensor(intrinsics, dtype=torch.float32))  # normalised fx fy cx cy

    def project(
        self,
        indices: Tensor,
        height: int,
        width: int,
        lidar_to_camera: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> VoxelPixels:
        """indices K x 4 -> the voxels that land inside the map. Optional per-sample cameras: lidar_to_camera
        B x 4 x 4 and intrinsics B x 4 (normalised fx, fy, cx, cy), indexed by each voxel's batch column."""
        if height < 1 or width < 1:
            raise VxpError(f"projection: feature map must be at least 1 x 1, got {height} x {width}")
        if lidar_to_camera is not None and (
            lidar_to_camera.dim() != 3 or lidar_to_camera.size(1) != 4 or lidar_to_camera.size(2) != 4
        ):
            raise VxpError("projection: per-sample lidar_to_camera must be B x 4 x 4, got "
                           + str(lidar_to_camera.shape))
        if intrinsics is not None and (intrinsics.dim() != 2 or intrinsics.size(1) != 4):
            raise VxpError("projection: per-sample intrinsics must be B x 4 (fx, fy, cx, cy), got "
                           + str(intrinsics.shape))
        batch = indices[:, 0]
        points = self.voxel_centres(indices)
        # R p + t as products and sums, not a matmul: a caller's autocast cannot put them in bf16, which would
        # move a voxel 50 m away by ~0.2 m.
        if lidar_to_camera is None:
            camera = ((points.unsqueeze(1) * self.lidar_to_camera[:3, :3].unsqueeze(0)).sum(2)
                      + self.lidar_to_camera[:3, 3])
        else:
            extrinsic = lidar_to_camera.to(points.dtype).index_select(0, batch)
            camera = (extrinsic[:, :3, :3] * points.unsqueeze(1)).sum(2) + extrinsic[:, :3, 3]
        k = self.intrinsics.unsqueeze(0) if intrinsics is None else intrinsics.to(points.dtype).index_select(0, batch)
        depth = camera[:, 2]
        safe = torch.where(depth > self.min_depth, depth, torch.ones_like(depth))  # no inf/nan for dropped voxels
        u = torch.floor((k[:, 0] * camera[:, 0] / safe + k[:, 2]) * width)
        v = torch.floor((k[:, 1] * camera[:, 1] / safe + k[:, 3]) * height)
        keep = (depth > self.min_depth) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        voxel = torch.nonzero(keep).squeeze(1)
        return VoxelPixels(batch[voxel], v[voxel].long(), u[voxel].long(), depth[voxel], voxel)

    def forward(
        self,
        x: SparseTensor,
        height: int,
        width: int,
        lidar_to_camera: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> PixelFeatures:
        p = self.project(x.indices, height, width, lidar_to_camera, intrinsics)
        return PixelFeatures(x.features.index_select(0, p.voxel), p.batch, p.v, p.u, p.depth)


class OrthoProjection(_VoxelGridMetrics):
    """Ortho-VXP: dense V_out max-pooled along x (orthographic front view), sampled onto the h x w map."""

    def forward(
        self,
        x: SparseTensor,
        height: int,
        width: int,
        lidar_to_camera: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> PixelFeatures:
        """The camera arguments are accepted for a common interface and unused: the projection is orthographic."""
        if height < 1 or width < 1:
            raise VxpError(f"projection: feature map must be at least 1 x 1, got {height} x {width}")
        size_z, size_y, size_x = self.output_shape[0], self.output_shape[1], self.output_shape[2]
        device = x.features.device
        column = (x.indices[:, 0] * size_z + x.indices[:, 1]) * size_y + x.indices[:, 2]  # (batch, z, y) cell
        cells = x.batch_size * size_z * size_y
        channels = x.features.size(1)
        front = x.features.new_zeros((cells, channels)).scatter_reduce(
            0, column.unsqueeze(1).expand(-1, channels), x.features, reduce="amax", include_self=True
        )  # empty voxels of the dense grid count as 0 in the max
        nearest_x = torch.full((cells,), size_x, dtype=torch.long, device=device).scatter_reduce(
            0, column, x.indices[:, 3], reduce="amin", include_self=True
        )
        b = torch.arange(x.batch_size, device=device).view(-1, 1, 1)
        rows = size_z - 1 - torch.div(torch.arange(height, device=device) * size_z, height, rounding_mode="floor")
        cols = size_y - 1 - torch.div(torch.arange(width, device=device) * size_y, width, rounding_mode="floor")
        cell = ((b * size_z + rows.view(1, -1, 1)) * size_y + cols.view(1, 1, -1)).reshape(-1)
        keep = torch.nonzero(nearest_x.index_select(0, cell) < size_x).squeeze(1)
        cell = cell.index_select(0, keep)
        batch = torch.div(keep, height * width, rounding_mode="floor")
        v = torch.div(keep, width, rounding_mode="floor") % height
        u = keep % width
        depth = nearest_x.index_select(0, cell).to(x.features.dtype) * self.out_voxel_size[0]
        depth = depth + self.out_voxel_size[0] / 2 + self.range_min[0]
        return PixelFeatures(front.index_select(0, cell), batch, v, u, depth)
