"""LIP-Loc's range image (model/nets/range_image.py) on a real KITTI HDL-64E scan and on points placed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.errors import VxpError
from model.nets.range_image import RangeImage, RangeImageConfig
from tests.paths import KITTI_OBJECT

KITTI_LIDAR_HEIGHT_M = 1.73  # the Velodyne above the road (KITTI setup)


def _kitti_scan(frame: int = 0) -> torch.Tensor:
    raw = np.fromfile(KITTI_OBJECT / "velodyne" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)
    return torch.from_numpy(raw)


def _reference_image(points: np.ndarray, cfg: RangeImageConfig) -> np.ndarray:
    """The same projection written point by point: the nearest in-range point of each pixel, over max range."""
    image = np.full((cfg.rows, cfg.columns), np.inf)
    fov_up, fov = math.radians(cfg.fov_up_deg), math.radians(cfg.fov_up_deg - cfg.fov_down_deg)
    for x, y, z in points[:, :3].astype(np.float64):
        r = math.sqrt(x * x + y * y + z * z)
        if not 0 < r <= cfg.max_range_m:
            continue
        row = math.floor((fov_up - math.asin(z / r)) / fov * cfg.rows)
        column = min(math.floor(0.5 * (1 - math.atan2(y, x) / math.pi) * cfg.columns), cfg.columns - 1)
        if 0 <= row < cfg.rows:
            image[row, column] = min(image[row, column], r)
    image = np.where(np.isinf(image), 0.0, image / cfg.max_range_m)
    first = (cfg.columns - cfg.crop_columns) // 2
    return image[: cfg.crop_rows, first: first + cfg.crop_columns]


def test_kitti_scan_fills_the_reference_crop_with_its_nearest_returns() -> None:
    cfg = RangeImageConfig()
    points = _kitti_scan()
    image = RangeImage(cfg)(points)
    # LIP-Loc's crop: the top 32 of 64 rows, the middle third of 900 columns; one value in three channels
    assert image.shape == (3, 32, 300) and torch.equal(image[0], image[1]) and torch.equal(image[0], image[2])
    assert float(image.min()) >= 0 and float(image.max()) <= 1
    # a 64-beam scan fills nearly every pixel of a 64-row image's upper half in front of the car
    assert float((image[0] > 0).float().mean()) > 0.85
    np.testing.assert_allclose(image[0].numpy(), _reference_image(points.numpy(), cfg), rtol=1e-5, atol=1e-6)


def test_kitti_ground_rows_lie_at_the_range_the_sensor_height_gives() -> None:
    """Below the horizon in front of the car the nearest return is the road: range = height / sin(-elevation)."""
    cfg = RangeImageConfig(crop_rows=64, crop_azimuth_deg=30.0)
    ranges = RangeImage(cfg)(_kitti_scan())[0] * cfg.max_range_m
    checked = 0
    for row in range(cfg.rows):
        elevation = cfg.fov_up_deg - (row + 0.5) * (cfg.fov_up_deg - cfg.fov_down_deg) / cfg.rows
        returns = ranges[row][ranges[row] > 0]
        if -21 < elevation < -12 and len(returns) > 20:
            expected = KITTI_LIDAR_HEIGHT_M / math.sin(math.radians(-elevation))
            assert float(returns.median()) == pytest.approx(expected, rel=0.12), (row, elevation)
            checked += 1
    assert checked >= 15


def test_points_land_on_their_pixel_and_the_nearest_one_wins() -> None:
    cfg = RangeImageConfig(rows=8, columns=36, fov_up_deg=4.0, fov_down_deg=-12.0, crop_rows=8, crop_azimuth_deg=360)
    net = RangeImage(cfg)

    def point(azimuth_deg: float, elevation_deg: float, r: float) -> list[float]:
        a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
        return [r * math.cos(e) * math.cos(a), r * math.cos(e) * math.sin(a), r * math.sin(e), 0.5]

    # forward at +3 deg (row 0: 4 > 3 > 2); 10 m and 20 m on the same pixel: the 10 m one is kept
    # 45 deg to the left (column floor(0.5 * (1 - 0.25) * 36) = 13) at -5 deg (row floor(9 / 16 * 8) = 4)
    # outside: beyond max range, above the field of view, below it
    cloud = torch.tensor([point(1, 3, 20.0), point(1, 3, 10.0), point(45, -5, 5.0),
                          point(0, 0, 60.0), point(0, 10, 5.0), point(0, -20, 5.0)])
    image = net(cloud)[0]
    assert float(image[0, 17]) == pytest.approx(10.0 / 50.0)  # forward is the middle column: floor(0.5 * 36 - eps)
    assert float(image[4, 13]) == pytest.approx(5.0 / 50.0)
    assert int((image > 0).sum()) == 2  # nothing else landed anywhere


def test_scripted_batch_equals_eager_and_bad_input_is_named() -> None:
    net = RangeImage(RangeImageConfig(rows=16, columns=512, fov_up_deg=15.0, fov_down_deg=-15.0, crop_rows=16,
                                      crop_azimuth_deg=80.0))
    scripted = torch.jit.script(net)
    clouds = [_kitti_scan(0), _kitti_scan(1)[:, :3]]
    batch = scripted.batch(clouds)
    assert batch.shape == (2, 3, 16, 114)
    assert torch.equal(batch[0], net(clouds[0])) and torch.equal(batch[1], net(clouds[1]))
    with pytest.raises(Exception, match="N x 3 or N x 4"):
        scripted(torch.zeros(5, 2))
    with pytest.raises(VxpError, match="crop_rows"):
        RangeImageConfig(rows=16, crop_rows=32)
    with pytest.raises(VxpError, match="fov_up_deg > fov_down_deg"):
        RangeImageConfig(fov_up_deg=-30.0)
