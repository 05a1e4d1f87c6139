"""`vxp bench georef` on the tiny town and the tiny exported run: scans placed in the world come back from the
service's cut, and the report has both databases for both modes."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np

from model.data.format import load_cloud, read_dataset
from model.synth.town import preset
from service.georef import to_sensor_frame, to_world_frame
from vxp.bench import georef


def test_placing_a_scan_in_the_world_is_undone_by_the_cut_transform(town: Path) -> None:
    dataset = read_dataset(town)
    scan = load_cloud(dataset.samples[0].cloud)
    world = to_world_frame(scan, 5_000_123.4, 500_456.7, 1.85, 2.5)
    assert np.abs(world[:, 0] - 500_456.7).max() < 150  # placed around the pose
    back = to_sensor_frame(world, 5_000_123.4, 500_456.7, 1.85, 2.5)
    np.testing.assert_allclose(back, scan, atol=1e-6)


def test_the_virtual_lidar_is_the_towns(town: Path) -> None:
    """The profile is the LiDAR the town was generated with (tests/conftest.py: the tiny preset), and the town's
    scans lie on its beams and azimuth steps."""
    dataset = read_dataset(town)
    lidar = georef.synthetic_lidar(dataset)
    generated = preset("tiny", 0).lidar
    assert (generated.beams, generated.azimuth_steps) == (16, 512)
    assert lidar == {"beams": 16, "top_deg": 15.0, "bottom_deg": -15.0, "azimuth_steps": 512}  # 16 beams span +-15 deg
    xyz = load_cloud(dataset.samples[0].cloud)[:, :3].astype(np.float64)
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) % 360
    beams = np.linspace(lidar["top_deg"], lidar["bottom_deg"], lidar["beams"])
    assert np.abs(elevation[:, None] - beams).min(1).max() < 0.01
    assert len(np.unique(np.abs(elevation[:, None] - beams).argmin(1))) > lidar["beams"] // 2  # most beams hit
    step = 360 / lidar["azimuth_steps"]
    off = np.abs(azimuth / step - np.round(azimuth / step))
    assert off.max() * step < 0.01


def test_the_benchmark_reports_every_database_for_both_modes(town: Path, artifacts: Path, tmp_path: Path) -> None:
    out = tmp_path / "georef.md"
    args = argparse.Namespace(data=town, artifacts=artifacts, lidar_height=1.85, tile_size=100.0, threads=1, out=out)
    assert georef.run(args) == 0
    report = out.read_text()
    rows = re.findall(r"^\| (2D-3D|3D-3D) \| (per-scan|georeferenced|georeferenced \+ virtual LiDAR) \| ([\d.]+)"
                      r" \| ([\d.]+) \| ([\d.]+) \| (\d+) \|$", report, flags=re.MULTILINE)
    kinds = ["per-scan", "georeferenced", "georeferenced + virtual LiDAR"]
    assert [(mode, kind) for mode, kind, *_ in rows] == [(m, k) for m in ("2D-3D", "3D-3D") for k in kinds]
    evaluated = {int(row[-1]) for row in rows}
    assert len(evaluated) == 1 and evaluated.pop() > 0  # the same queries against either database
    assert all(0 <= float(value) <= 100 for row in rows for value in row[2:5])
    assert "LAZ tiles" in report and "vxp bench georef" in report
