"""KITTI: calibration and projection on the three real frames; the odometry converter on a tiny raw download."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.stats import spearmanr

from model.convert import cli
from model.convert.kitti import (
    EVAL,
    SEQUENCE_SPACING_M,
    camera2_calibration,
    convert_kitti,
    object_lidar_to_camera2,
    parse_calib,
    read_regions,
    release_regions,
)
from model.data.format import Region, Thresholds, load_cloud, load_image, read_dataset
from model.data.geometry import positives, query_database, train_test_split
from model.errors import DatasetError, VxpError
from tests.model.fixtures_raw import kitti_scaled_p2, legs_trajectory, write_kitti_sequence
from tests.paths import KITTI_OBJECT

FRAMES = ("000000", "000001", "000002")


def object_frame(frame: str):
    path = KITTI_OBJECT / "calib" / f"{frame}.txt"
    calib = parse_calib(path)
    with Image.open(KITTI_OBJECT / "image_2" / f"{frame}.png") as im:
        width, height = im.size
    calibration = camera2_calibration(calib, object_lidar_to_camera2(calib, path), width, height, path)
    return calib, calibration, load_cloud(KITTI_OBJECT / "velodyne" / f"{frame}.bin")


@pytest.mark.parametrize("frame", FRAMES)
def test_real_object_calibration_and_scan_parse(frame):
    calib, calibration, scan = object_frame(frame)
    assert {"P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"} <= set(calib)
    E = calibration.extrinsic()
    assert np.allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-3)
    # The Velodyne looks forward: its x axis becomes the camera's z (optical) axis.
    assert E[2, 0] > 0.99
    assert scan.shape[1] == 4 and len(scan) > 100_000
    assert 0.5 < calibration.fx < 0.6 and 0.45 < calibration.cx < 0.52


@pytest.mark.parametrize("frame", FRAMES)
def test_projection_equals_devkit_p2_r0_tr(frame):
    """Calibration.project with T_cam2_rect @ R0_rect @ Tr_velo_to_cam reproduces the devkit's P2 @ R0 @ Tr."""
    calib, calibration, scan = object_frame(frame)
    uv, _, inside = calibration.project(scan)
    R0 = np.eye(4)
    R0[:3, :3] = calib["R0_rect"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3] = calib["Tr_velo_to_cam"].reshape(3, 4)
    homogeneous = np.concatenate([scan[:, :3], np.ones((len(scan), 1))], axis=1).astype(np.float64)
    pix = homogeneous @ (calib["P2"].reshape(3, 4) @ R0 @ Tr).T
    front = pix[:, 2] > 1
    assert np.allclose(uv[front], pix[front, :2] / pix[front, 2:3], atol=1e-6)
    assert inside.sum() > 10_000


def _overlay(image: np.ndarray, uv: np.ndarray, depth: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(image.shape[1] / 100, image.shape[0] / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(image)
    ax.scatter(uv[:, 0], uv[:, 1], c=np.minimum(depth, 40), s=0.3, cmap="jet_r")
    ax.set_axis_off()
    fig.savefig(path)
    plt.close(fig)


@pytest.mark.parametrize("frame", FRAMES)
def test_ground_points_land_below_horizon_with_depth_falling_downwards(frame, tmp_path):
    _, calibration, scan = object_frame(frame)
    uv, depth, inside = calibration.project(scan)
    # Horizon: where a far point at the LiDAR's own height lands (the camera looks nearly level).
    horizon_v = calibration.project(np.array([[500.0, 0.0, 0.0]]))[0][0, 1]
    ground = inside & (scan[:, 2] < -1.4) & (scan[:, 0] > 5) & (scan[:, 0] < 40) & (np.abs(scan[:, 1]) < 6)
    assert ground.sum() > 500
    assert np.mean(uv[ground, 1] > horizon_v) > 0.98
    rho = spearmanr(uv[ground, 1], depth[ground]).statistic
    assert rho < -0.9  # nearer ground is lower in the image
    # Points well above the LiDAR (2 m up, trees and walls) stay above the far-ground rows.
    high = inside & (scan[:, 2] > 1.0) & (depth > 10)
    assert np.median(uv[high, 1]) < np.median(uv[ground, 1])
    out = tmp_path / f"overlay_{frame}.png"
    _overlay(load_image(KITTI_OBJECT / "image_2" / f"{frame}.png"), uv[inside], depth[inside], out)
    assert out.stat().st_size > 10_000


# --------------------------------------------------------------------------------------------- odometry fixture

LOOP = [(0.0, 60.0), (np.pi / 2, 60.0), (np.pi, 60.0), (-np.pi / 2, 60.0), (0.0, 60.0), (np.pi / 2, 58.0)]
REGION_00 = Region("00_north", 45.0, 75.0, 15.0, 45.0)  # the loop's northern edge, driven twice


@pytest.fixture(scope="module")
def kitti_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("kitti_raw") / "dataset"
    xy, yaw = legs_trajectory(LOOP, 2.0)  # 20 m/s at 10 Hz: one lap of 240 m takes 12 s
    write_kitti_sequence(raw, "00", xy, yaw, missing_scans=(10,))
    xy3, yaw3 = legs_trajectory([(0.3, 98.0)], 2.0)
    write_kitti_sequence(raw, "03", xy3, yaw3, scale=1 / 18, seed=1, calib="03")
    return raw


@pytest.fixture(scope="module")
def converted(kitti_raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti_out")
    convert_kitti(kitti_raw, out, ("00", "03"), [("00", REGION_00)])
    return read_dataset(out)


def test_kitti_counts_runs_and_sampling(converted):
    assert converted.runs == ("00", "00_query", "03")
    path = np.array([len(converted.run_indices(r)) for r in converted.runs])
    # 1.5 laps = 358 m: database at 0, 20, ..., 340 m; queries at 5, ..., 345 m; 03: 0..80 m of 98 m.
    assert path.tolist() == [18, 18, 5]
    for run in converted.runs:
        xy = converted.positions(converted.run_indices(run))
        steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert np.all(steps > 10.0)  # straight legs: 20 m apart, corners cut to >= 14 m
    assert (Path(converted.root) / "contact_sheet.png").is_file()


def test_kitti_poses_become_northing_easting_yaw(converted):
    db = converted.run_indices("00")
    first, second, third = (converted.samples[i] for i in db[:3])
    assert (first.northing, first.easting, first.yaw) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert (second.northing, second.easting) == pytest.approx((22.0, 0.0), abs=1e-6)  # frame 10 has no scan
    assert (third.northing, third.easting, third.height) == pytest.approx((40.0, 0.0, 0.0), abs=1e-6)
    third_leg = [converted.samples[i] for i in db if 120 < converted.samples[i].timestamp_us * 1e-6 * 20 < 180]
    assert all(abs(abs(s.yaw) - np.pi) < 1e-6 for s in third_leg)  # driving south
    s03 = converted.samples[converted.run_indices("03")[1]]
    assert s03.easting - SEQUENCE_SPACING_M * 3 == pytest.approx(20 * np.sin(0.3), abs=1e-6)
    assert s03.northing == pytest.approx(20 * np.cos(0.3), abs=1e-6)
    assert s03.yaw == pytest.approx(0.3)


def test_kitti_missing_scan_shifts_its_sample_and_is_reported(kitti_raw, tmp_path, capsys):
    convert_kitti(kitti_raw, tmp_path / "out", ("00",), [("00", REGION_00)])
    text = capsys.readouterr().out
    assert "00: 1 (velodyne/NNNNNN.bin missing)" in text
    ds = read_dataset(tmp_path / "out")
    times = ds.timestamps_s(ds.run_indices("00"))
    assert 1.0 not in np.round(times, 3) and 1.1 in np.round(times, 3)  # frame 10 (20 m) -> frame 11


def test_kitti_split_and_revisit_positives(converted):
    h = converted.header
    assert h.eval == EVAL and h.eval.min_time_gap_s == 10.0
    train, test = train_test_split(converted)
    test_runs = {converted.samples[i].run for i in test}
    assert test_runs <= {"00", "00_query"} and len(test) > 0
    assert len(train) + len(test) == len(converted)
    queries, database = query_database(converted, "00_query", "00")
    q_xy, d_xy = converted.positions(queries), converted.positions(database)
    q_t, d_t = converted.timestamps_s(queries), converted.timestamps_s(database)
    pos = positives(q_xy, converted.yaws(queries), d_xy, converted.yaws(database), h.eval, q_t, d_t)
    assert (q_t < 12.0).any() and (q_t >= 12.0).any()  # the region is driven in both laps
    for q, p in enumerate(pos):
        if q_t[q] < 12.0:
            assert len(p) == 0  # first pass: every nearby database frame is too recent
        else:
            assert len(p) > 0  # second pass over the northern edge: the first pass is >= 10 s older
            assert np.all(d_t[p] <= q_t[q] - 10.0)
    # Without the time rule the first-pass queries would match their own neighbours.
    no_gap = positives(q_xy, converted.yaws(queries), d_xy, converted.yaws(database), Thresholds(20.0, yaw_rad=0.5))
    assert any(len(p) for q, p in enumerate(no_gap) if q_t[q] < 12.0)


def test_kitti_other_calibration_resampled_into_reference_camera(kitti_raw, converted):
    """Sequence 03 has its own P2, Tr and image size: its images are resampled and its clouds moved so that
    the dataset's one calibration projects them exactly as 03's own would."""
    from model.convert.kitti import read_sequence

    own = read_sequence(kitti_raw, "03").calibration
    ref = converted.header.calibration
    assert (own.image_width, own.image_height) != (ref.image_width, ref.image_height)
    sample = converted.samples[converted.run_indices("03")[2]]
    frame = int(sample.cloud.stem)
    raw_scan = load_cloud(kitti_raw / "sequences" / "03" / "velodyne" / f"{frame:06d}.bin")
    uv_own, _, inside_own = own.project(raw_scan)
    uv_ref, _, _ = ref.project(load_cloud(sample.cloud))
    K_own = own.intrinsics_matrix(own.image_width, own.image_height)
    K_ref = ref.intrinsics_matrix(ref.image_width, ref.image_height)
    expected = (np.c_[uv_own, np.ones(len(uv_own))] @ (K_ref @ np.linalg.inv(K_own)).T)[:, :2]
    assert np.allclose(uv_ref[inside_own], expected[inside_own], atol=1e-3)
    # The resampled image's colours still encode the reference camera's rays (red = 128 + 100 x/z).
    image = load_image(sample.image).astype(np.float64)
    assert image.shape[:2] == (ref.image_height, ref.image_width)
    u = np.arange(ref.image_width)
    ray_x = (u - K_ref[0, 2]) / K_ref[0, 0]
    row = image[ref.image_height // 2, 2:-2, 0]
    assert np.allclose(row, np.clip(128 + 100 * ray_x[2:-2], 0, 255), atol=4)
    P2_own = kitti_scaled_p2("03", 1 / 18)
    assert own.fx * own.image_width == pytest.approx(P2_own[0, 0])


def test_kitti_missing_or_partial_download_errors(kitti_raw, tmp_path):
    with pytest.raises(DatasetError, match="sequences"):
        convert_kitti(tmp_path / "nothing", tmp_path / "out")
    with pytest.raises(DatasetError, match=r"sequences/05: folder missing"):
        convert_kitti(kitti_raw, tmp_path / "out", ("00", "05"))
    broken = tmp_path / "broken"
    xy, yaw = legs_trajectory([(0.0, 20.0)], 2.0)
    write_kitti_sequence(broken, "04", xy, yaw)
    (broken / "poses" / "04.txt").write_text("".join((broken / "poses" / "04.txt").read_text().splitlines(True)[:-2]))
    with pytest.raises(DatasetError, match=r"poses/04.txt: 9 poses but .*times.txt has 11 frames"):
        convert_kitti(broken, tmp_path / "out", ("04",))
    (broken / "poses" / "04.txt").unlink()
    with pytest.raises(DatasetError, match=r"poses/04.txt: file missing"):
        convert_kitti(broken, tmp_path / "out", ("04",))


def test_kitti_regions_from_release_origin_and_yaml(tmp_path):
    boxes = release_regions(613000.0, 4116000.0)
    assert [s for s, _ in boxes] == ["00"] * 4
    first = boxes[0][1]
    assert (first.northing_min, first.northing_max, first.easting_min, first.easting_max) == (
        280.0,
        380.0,
        130.0,
        230.0,
    )
    path = tmp_path / "regions.yaml"
    path.write_text("- {sequence: 2, name: a, northing: 10, easting: -5, half_size_m: 20}\n")
    [(seq, region)] = read_regions(path)
    assert seq == "02" and (region.northing_min, region.easting_max) == (-10.0, 15.0)
    path.write_text("- {sequence: 2, northing: x}\n")
    with pytest.raises(DatasetError, match="entry 1"):
        read_regions(path)


def test_kitti_cli_converts_and_requires_regions(kitti_raw, tmp_path):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(VxpError, match="--release-origin"):
        cli.run(parser.parse_args(["kitti", str(kitti_raw), str(tmp_path / "a"), "--sequences", "0"]))
    regions = tmp_path / "regions.yaml"
    regions.write_text("- {sequence: '00', name: n, northing: 60, easting: 30, half_size_m: 15}\n")
    args = parser.parse_args(
        ["kitti", str(kitti_raw), str(tmp_path / "b"), "--sequences", "0", "--regions", str(regions)]
    )
    assert cli.run(args) == 0
    ds = read_dataset(tmp_path / "b")
    assert ds.runs == ("00", "00_query") and ds.header.test_regions[0].name == "n"
