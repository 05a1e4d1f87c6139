"""Contact sheet of any place dataset: sample choice per condition, a readable PNG, projected points drawn."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from model.data.contact_sheet import pick_samples, write_contact_sheet
from model.data.format import Calibration, Header, Region, Sample, Thresholds, read_dataset, save_cloud, write_dataset

LIDAR_TO_CAMERA = ((0.0, -1.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def make_dataset(root: Path, cloud_x: float, conditions: tuple[str, ...] = ("sun", "rain", "")) -> Path:
    """Two runs of grey images; each cloud is a wall of points at x = cloud_x in the LiDAR frame
    (in front of the camera for positive x, behind it for negative x)."""
    header = Header(
        name="sheet",
        calibration=Calibration(64, 48, 0.6, 0.8, 0.5, 0.5, LIDAR_TO_CAMERA),
        train=Thresholds(positive_m=10, negative_m=25, yaw_rad=0.5),
        eval=Thresholds(positive_m=20, yaw_rad=0.5),
        test_regions=(Region("box", 0.0, 12.0, -1.0, 1.0),),
        runs=("r0", "r1"),
    )
    y, z = np.meshgrid(np.linspace(-3, 3, 30), np.linspace(-2, 2, 20))
    wall = np.stack([np.full(y.size, cloud_x), y.ravel(), z.ravel()], axis=1)
    samples = []
    for r, run in enumerate(header.runs):
        for i in range(6):
            image = root / "runs" / run / "images" / f"{i}.png"
            image.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.full((48, 64, 3), 128, np.uint8)).save(image)
            cloud = root / "runs" / run / "clouds" / f"{i}.bin"
            save_cloud(cloud, wall)
            samples.append(Sample(run, i, 5.0 * i, 0.2 * r, 0.0, 0.0, image, cloud, conditions[i % len(conditions)]))
    write_dataset(root, header, samples)
    return root


def colourful_pixels(image: np.ndarray) -> int:
    """Pixels far from grey (the depth colour map draws saturated colours)."""
    return int((image.max(-1) - image.min(-1) > 60).sum())


def test_pick_samples_spreads_over_each_condition(tmp_path: Path) -> None:
    ds = read_dataset(make_dataset(tmp_path, 8.0))
    picks = pick_samples(ds, 2)
    assert set(picks) == {"sun", "rain", "-"}
    for condition, indices in picks.items():
        label = "" if condition == "-" else condition
        assert len(indices) == 2 and all(ds.samples[i].condition == label for i in indices)
        members = [i for i, s in enumerate(ds.samples) if s.condition == label]
        assert indices == [members[0], members[-1]]


def test_sheet_is_a_png_with_one_row_per_condition(tmp_path: Path) -> None:
    ds = read_dataset(make_dataset(tmp_path / "d", 8.0))
    path = write_contact_sheet(ds, tmp_path / "sheet.png", samples_per_condition=2)
    with Image.open(path) as im:
        assert im.format == "PNG"
        width, height = im.size
    assert width > 600 and height > 500


def test_projected_points_are_drawn_over_the_images(tmp_path: Path) -> None:
    front = write_contact_sheet(read_dataset(make_dataset(tmp_path / "front", 8.0, ("x",))), tmp_path / "front.png", 1)
    behind = write_contact_sheet(
        read_dataset(make_dataset(tmp_path / "behind", -8.0, ("x",))), tmp_path / "behind.png", 1
    )
    a, b = (np.asarray(Image.open(p).convert("RGB")).astype(int) for p in (front, behind))
    assert a.shape == b.shape
    # Behind the camera nothing projects: the grey image stays grey. In front, coloured depth dots cover it.
    assert colourful_pixels(a) > colourful_pixels(b) + 500
