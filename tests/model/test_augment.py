"""Augmentations: reproducible for a seed, identity at zero strength, geometry of mirror and rigid transforms."""

from __future__ import annotations

import math

import pytest
import torch

from model.train.augment import (
    CloudAugmentConfig,
    ImageAugmentConfig,
    ScanAugmentConfig,
    _hsv_to_rgb,
    _rgb_to_hsv,
    augment_images,
    augment_scan,
    joint_mirror,
    random_affine,
    random_rigid,
)


def pdist(points: torch.Tensor) -> torch.Tensor:
    return (points[:, None, :3] - points[None, :, :3]).norm(dim=-1)


NONE = ImageAugmentConfig(brightness=0, contrast=0, saturation=0, hue=0, rotation_deg=0, translate=0)


def test_same_seed_same_augmentation_and_each_image_its_own() -> None:
    image = torch.rand(1, 3, 24, 32).expand(2, 3, 24, 32)
    a = augment_images(image, ImageAugmentConfig(), torch.Generator().manual_seed(3))
    b = augment_images(image, ImageAugmentConfig(), torch.Generator().manual_seed(3))
    c = augment_images(image, ImageAugmentConfig(), torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.allclose(a[0], a[1])  # two copies of one image get different factors
    assert a.min() >= 0 and a.max() <= 1


def test_zero_strength_is_identity_and_hsv_round_trips() -> None:
    image = torch.rand(2, 3, 24, 32)
    assert torch.allclose(augment_images(image, NONE, torch.Generator().manual_seed(0)), image, atol=1e-5)
    assert torch.allclose(_hsv_to_rgb(_rgb_to_hsv(image)), image, atol=1e-5)
    assert torch.allclose(_hsv_to_rgb(_rgb_to_hsv(image[0])), image[0], atol=1e-5)


def test_translation_moves_content_by_the_drawn_fraction() -> None:
    image = torch.zeros(1, 3, 20, 40)
    image[:, :, 10, 20] = 1.0
    cfg = ImageAugmentConfig(brightness=0, contrast=0, saturation=0, hue=0, rotation_deg=0, translate=0.1)
    g = torch.Generator().manual_seed(1)
    out = random_affine(image, cfg, g)
    # Replay the draws: rotation first, then tx, ty (fractions of width/height).
    g = torch.Generator().manual_seed(1)
    torch.empty(1).uniform_(0, 0, generator=g)
    tx = float(torch.empty(1).uniform_(-0.1, 0.1, generator=g))
    ty = float(torch.empty(1).uniform_(-0.1, 0.1, generator=g))
    v, u = divmod(int(out[0, 0].argmax()), 40)
    assert abs(u - (20 + tx * 40)) <= 1 and abs(v - (10 + ty * 20)) <= 1


def test_joint_mirror_flips_image_and_negates_lidar_y() -> None:
    image = torch.arange(6.0).reshape(1, 1, 6).expand(3, 2, 6)
    points = torch.tensor([[1.0, 2.0, 3.0, 0.5]])
    flipped, mirrored = joint_mirror(image, points)
    assert flipped[0, 0].tolist() == [5, 4, 3, 2, 1, 0]
    assert mirrored.tolist() == [[1.0, -2.0, 3.0, 0.5]]


def test_rigid_transform_stays_within_bounds_and_keeps_distances() -> None:
    points = torch.randn(50, 4) * 10
    cfg = CloudAugmentConfig()
    out = random_rigid(points, cfg, torch.Generator().manual_seed(0))
    assert torch.allclose(pdist(out), pdist(points), atol=1e-3)
    assert torch.equal(out[:, 3], points[:, 3])
    centroid_shift = (out[:, :3].mean(0) - points[:, :3].mean(0)).abs()
    # A rotation of <= 10 deg about the origin moves the centroid by at most |c| * 2 sin(5 deg), plus 1.5 m per axis.
    bound = points[:, :3].mean(0).norm() * 2 * math.sin(math.radians(5.2)) + 1.5
    assert (centroid_shift <= bound + 1e-4).all()


def test_scan_augmentation_keeps_positions_and_draws_per_seed() -> None:
    points = torch.rand(2000, 4) * torch.tensor([40.0, 40.0, 5.0, 1.0])
    cfg = ScanAugmentConfig(point_dropout=0.5, intensity_scale=0.3)
    a = augment_scan(points, cfg, torch.Generator().manual_seed(1))
    assert torch.equal(a, augment_scan(points, cfg, torch.Generator().manual_seed(1)))
    assert not torch.equal(a, augment_scan(points, cfg, torch.Generator().manual_seed(2)))
    assert 0.45 * len(points) < len(a) < len(points)
    # every kept point is one of the scan's, at the same place, its intensity scaled by one factor in [0.7, 1.3]
    match = (a[:, None, :3] == points[None, :, :3]).all(-1)
    assert (match.sum(1) == 1).all()
    ratio = a[:, 3] / points[match.int().argmax(1), 3]
    assert torch.allclose(ratio, ratio[0].expand_as(ratio)) and 0.7 <= float(ratio[0]) <= 1.3


def test_scan_augmentation_off_is_identity_and_bad_strengths_are_refused() -> None:
    points = torch.rand(100, 4)
    assert torch.equal(augment_scan(points, ScanAugmentConfig(), torch.Generator().manual_seed(0)), points)
    with pytest.raises(ValueError, match="point_dropout"):
        ScanAugmentConfig(point_dropout=1.0)
    with pytest.raises(ValueError, match="intensity_scale"):
        ScanAugmentConfig(intensity_scale=-0.1)
