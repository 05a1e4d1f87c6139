"""Synthetic town (`vxp synth`): determinism, format, geometric truth of the rig, conditions, GPS noise, scan
offsets, test regions and the route, all on the tiny preset (the small preset only for route geometry)."""

from __future__ import annotations

import argparse
import csv
import hashlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from model.data.format import load_image, read_dataset
from model.data.geometry import in_test_regions
from model.errors import VxpError
from model.synth.cli import add_arguments, config_from_args
from model.synth.lidar import scan
from model.synth.route import vehicle_to_world
from model.synth.town import build_town, calibration, generate, preset, setup_run
from vxp.cli import main


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    assert main(["synth", str(out), "--preset", "tiny", "--seed", "0"]) == 0
    return out


def truth(root: Path, run: str) -> list[dict[str, float]]:
    with (root / "runs" / run / "truth.csv").open(newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def file_hashes(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_gives_identical_bytes(tiny: Path, tmp_path: Path) -> None:
    generate(preset("tiny", 0), tmp_path / "again", progress=False)
    first, second = file_hashes(tiny), file_hashes(tmp_path / "again")
    assert len(first) > 100 and "contact_sheet.png" in first
    assert first == second


def test_different_seed_gives_a_different_town() -> None:
    a, b = build_town(preset("tiny", 0)), build_town(preset("tiny", 1))
    assert not np.array_equal(a.world.vertices[:2000], b.world.vertices[:2000])


def test_output_validates_and_follows_the_protocol(tiny: Path) -> None:
    config = preset("tiny", 0)
    ds = read_dataset(tiny)
    assert len(ds) == config.runs * config.samples_per_run
    assert ds.header.calibration == calibration(config.camera, config.lidar)
    assert (ds.header.train.positive_m, ds.header.train.negative_m, ds.header.train.yaw_rad) == (10.0, 25.0, 0.5)
    assert (ds.header.eval.positive_m, ds.header.eval.yaw_rad) == (20.0, 0.5)
    assert len(ds.header.test_regions) >= 4
    assert {s.condition for s in ds.samples} == {"day", "night"}
    assert load_image(ds.samples[0].image).shape == (config.camera.height, config.camera.width, 3)
    # Samples every 5 m along the route: consecutive truth positions of a run are about 5 m apart.
    rows = truth(tiny, "run00")
    steps = np.diff([r["image_s"] for r in rows])
    assert np.allclose(steps, 5.0)
    assert (tiny / "contact_sheet.png").stat().st_size > 10_000


def test_rig_is_a_roof_lidar_and_a_windscreen_camera() -> None:
    config = preset("small", 0)
    cal = calibration(config.camera, config.lidar)
    camera_in_lidar = np.linalg.inv(cal.extrinsic())[:3, 3]
    assert 0.5 <= camera_in_lidar[0] <= 1.0  # ahead of the LiDAR
    assert -0.6 <= camera_in_lidar[2] <= -0.3  # below it
    hfov = 2 * np.degrees(np.arctan(0.5 / cal.fx))
    assert 70 <= hfov <= 90
    # LiDAR forward (x) looks along the camera's optical axis (z), LiDAR up (z) is camera up (-y).
    rot = cal.extrinsic()[:3, :3]
    assert rot[2, 0] > 0.99 and rot[1, 2] < -0.99


def _synchronised_frame(root: Path, offset: np.ndarray | None = None) -> float:
    """Share of in-image LiDAR points whose depth agrees with the camera's ray-cast depth at their pixel, with
    the header's calibration (optionally perturbed by a LiDAR-frame translation `offset`)."""
    config = preset("tiny", 0)
    town = build_town(config)
    run = setup_run(town, 0)
    pose = vehicle_to_world(run.drive.pose(30.0)[0])
    cloud = scan(run.scene, run.conditions, config.lidar, pose, np.random.default_rng(1))
    cal = read_dataset(root).header.calibration
    points = cloud[:, :3] + (0 if offset is None else offset)
    uv, d, inside = cal.project(points)
    assert inside.sum() > 300
    # The camera's own ray through each projected point (rays have z = 1 in the camera frame: t is depth).
    cam_to_world = pose @ config.camera.camera_to_vehicle()
    rays = config.camera.pixel_rays(uv[inside]) @ cam_to_world[:3, :3].T
    seen = run.scene.cast(cam_to_world[:3, 3], rays).t
    return float(np.mean(np.abs(seen - d[inside]) < np.maximum(0.1, 0.01 * d[inside])))


def test_geometric_truth_lidar_depth_matches_camera_depth(tiny: Path) -> None:
    assert _synchronised_frame(tiny) >= 0.95
    # The check can fail: a 1 m calibration error breaks the agreement.
    assert _synchronised_frame(tiny, offset=np.array([0.0, 1.0, 0.0])) < 0.8


def test_night_is_far_darker_than_day(tiny: Path) -> None:
    ds = read_dataset(tiny)
    brightness = {
        c: np.mean([load_image(s.image).mean() for s in ds.samples if s.condition == c]) for c in ("day", "night")
    }
    assert brightness["night"] < 0.5 * brightness["day"]


def test_parked_cars_change_between_runs(tiny: Path) -> None:
    slots = [
        set(yaml.safe_load((tiny / "runs" / r / "conditions.yaml").read_text())["parked_slots"])
        for r in ("run00", "run01")
    ]
    assert slots[0] and slots[1] and slots[0] != slots[1]
    town = build_town(preset("tiny", 0))
    cars = [setup_run(town, i).scene.records for i in (0, 1)]
    assert len(cars[0]) != len(cars[1]) or not np.array_equal(cars[0], cars[1])


def test_gps_noise_present_and_truth_kept_apart(tiny: Path) -> None:
    ds = read_dataset(tiny)
    for run in ds.runs:
        measured = ds.positions(ds.run_indices(run))
        true = np.array([[r["image_northing"], r["image_easting"]] for r in truth(tiny, run)])
        error = np.linalg.norm(measured - true, axis=1)
        assert 0.2 < error.mean() < 3.0


def test_scan_offset_within_the_configured_bound(tiny: Path) -> None:
    bound = preset("tiny", 0).scan_offset_m
    for run in ("run00", "run01"):
        rows = truth(tiny, run)
        offsets = np.array([r["scan_offset_m"] for r in rows])
        assert np.all(np.abs(offsets) <= bound) and offsets.std() > bound / 4
        apart = np.hypot(
            [r["scan_northing"] - r["image_northing"] for r in rows],
            [r["scan_easting"] - r["image_easting"] for r in rows],
        )
        assert np.all(apart <= bound + 0.5)


def test_test_regions_hold_samples_of_every_run(tiny: Path) -> None:
    ds = read_dataset(tiny)
    for region in ds.header.test_regions:
        for run in ds.runs:
            xy = ds.positions(ds.run_indices(run))
            assert in_test_regions(xy, (region,)).any(), f"{region.name} holds no sample of {run}"


def test_small_preset_route_has_loops_revisits_and_a_test_share() -> None:
    config = preset("small", 0)
    town = build_town(config)
    drive = setup_run(town, 0).drive
    s = drive.start_m + np.arange(config.samples_per_run) * config.spacing_m
    poses = drive.pose(s)
    inside = in_test_regions(poses[:, 1::-1], town.regions)
    assert 0.1 <= inside.mean() <= 0.2 and len(town.regions) >= 4
    # Revisits: places passed again much later along the route, in the same and in the opposite direction.
    d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1)
    later = np.abs(s[:, None] - s[None, :]) > 100
    dyaw = np.abs(np.angle(np.exp(1j * (poses[:, None, 2] - poses[None, :, 2]))))
    assert (later & (d < 5) & (dyaw < 0.5)).any()
    assert (later & (d < 6) & (dyaw > np.pi - 0.5)).any()


def test_cli_refuses_to_overwrite_and_rejects_bad_options(tiny: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["synth", str(tiny), "--preset", "tiny"]) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    assert main(["synth", str(tiny / "x"), "--preset", "tiny", "--runs", "0"]) == 2
    assert "--runs must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", str(tiny / "y"), "--beams", "20"])
    with pytest.raises(SystemExit):
        main(["synth", str(tiny / "y"), "--image-size", "320by240"])


def test_config_from_cli_overrides() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        [
            "o",
            "--preset",
            "tiny",
            "--image-size",
            "160x120",
            "--beams",
            "64",
            "--scan-offset",
            "2",
            "--gps-noise",
            "0",
            "--runs",
            "3",
        ]
    )
    config = config_from_args(args)
    assert (config.camera.width, config.camera.height, config.lidar.beams) == (160, 120, 64)
    assert (config.scan_offset_m, config.gps_noise_m, config.runs) == (2.0, 0.0, 3)
    with pytest.raises(VxpError):
        config_from_args(parser.parse_args(["o", "--scan-offset", "-1"]))
