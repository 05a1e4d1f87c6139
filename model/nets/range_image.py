"""The LiDAR range image of LIP-Loc (Shubodh et al., 2024): a spherical projection of a scan, cropped to the
camera's view, as a 3-channel image that an image backbone reads.

    pixel (row, column) of a point: row = floor((fov_up - elevation) / (fov_up - fov_down) * rows)
                                    column = floor(0.5 * (1 - azimuth / pi) * columns)   (azimuth 0: +x, forward)
Each pixel keeps its nearest point; its value is range / max_range in [0, 1] (0: no return), the same in all three
channels. Points farther than max_range, or outside the vertical field of view, belong to no pixel (LIP-Loc
clamps the latter onto the edge rows, which folds the rays of a sensor with a wider field of view onto them). The
crop keeps the top `crop_rows` rows and the `crop_azimuth_deg` around forward: LIP-Loc's 64 x 900 image,
+3 / -25 degrees, cropped to the top 32 rows and the middle third (120 degrees).
The module compiles with torch.jit.script (the exported cloud encoder starts from raw points).
"""

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from model.errors import VxpError


@dataclass(frozen=True)
class RangeImageConfig:
    rows: int = 64
    columns: int = 900  # over 360 degrees
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    max_range_m: float = 50.0
    crop_rows: int = 32  # the top rows kept
    crop_azimuth_deg: float = 120.0  # kept around forward (+x); 360 keeps the whole sweep

    def __post_init__(self) -> None:
        if self.rows < 1 or self.columns < 1 or not 1 <= self.crop_rows <= self.rows:
            raise VxpError(f"range image: need rows, columns >= 1 and 1 <= crop_rows <= rows, got {self}")
        if self.fov_up_deg <= self.fov_down_deg or self.max_range_m <= 0:
            raise VxpError(f"range image: need fov_up_deg > fov_down_deg and max_range_m > 0, got {self}")
        if not 0 < self.crop_azimuth_deg <= 360 or self.crop_columns < 1:
            raise VxpError(f"range image: crop_azimuth_deg must be in (0, 360] and keep a column, got {self}")

    @property
    def crop_columns(self) -> int:
        return round(self.columns * self.crop_azimuth_deg / 360.0)

    @property
    def shape(self) -> tuple[int, int]:
        """Height and width of the cropped image."""
        return self.crop_rows, self.crop_columns


class RangeImage(nn.Module):
    def __init__(self, config: RangeImageConfig = RangeImageConfig()):
        super().__init__()
        self.rows = config.rows
        self.columns = config.columns
        self.fov_up = float(torch.deg2rad(torch.tensor(config.fov_up_deg)))
        self.fov = float(torch.deg2rad(torch.tensor(config.fov_up_deg - config.fov_down_deg)))
        self.max_range = config.max_range_m
        self.crop_rows = config.crop_rows
        self.crop_columns = config.crop_columns
        self.first_column = (config.columns - config.crop_columns) // 2

    def forward(self, points: Tensor) -> Tensor:
        """N x 3 | N x 4 points (LiDAR frame, metres) -> 3 x crop_rows x crop_columns in [0, 1]."""
        if points.dim() != 2 or (points.size(1) != 3 and points.size(1) != 4):
            raise VxpError("range image: a point cloud must be N x 3 or N x 4, got shape " + str(points.shape))
        xyz = points[:, :3].to(torch.float32)
        depth = torch.linalg.vector_norm(xyz, dim=1)
        keep = (depth > 0) & (depth <= self.max_range)
        xyz, depth = xyz[keep], depth[keep]
        elevation = torch.asin(xyz[:, 2] / depth)
        row = torch.floor((self.fov_up - elevation) / self.fov * self.rows).long()
        azimuth = torch.atan2(xyz[:, 1], xyz[:, 0])
        column = torch.floor(0.5 * (1.0 - azimuth / torch.pi) * self.columns).long().clamp(0, self.columns - 1)
        inside = (row >= 0) & (row < self.rows)
        row, column, depth = row[inside], column[inside], depth[inside]
        image = torch.full((self.rows * self.columns,), float("inf"), dtype=torch.float32, device=points.device)
        image = image.scatter_reduce(0, row * self.columns + column, depth, reduce="amin")
        image = torch.where(torch.isinf(image), torch.zeros_like(image), image / self.max_range)
        columns = slice(self.first_column, self.first_column + self.crop_columns)
        image = image.view(self.rows, self.columns)[: self.crop_rows, columns]
        return image.unsqueeze(0).expand(3, -1, -1).contiguous()

    @torch.jit.export
    def batch(self, clouds: list[Tensor]) -> Tensor:
        """B clouds -> B x 3 x crop_rows x crop_columns."""
        return torch.stack([self.forward(cloud) for cloud in clouds])
