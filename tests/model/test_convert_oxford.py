"""Oxford RobotCar: the converter on a tiny raw download laid out like the dataset and its SDK."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from model.convert import cli
from model.convert.oxford import EVAL, REGION_CENTRES, convert_oxford, demosaic_gbrg, read_camera_model, read_ins
from model.data.format import load_cloud, load_image, read_dataset
from model.data.geometry import positives, train_test_split
from model.errors import DatasetError
from tests.model.fixtures_raw import (
    OXFORD_INS_ABOVE_GROUND_M,
    OXFORD_PINHOLE,
    OXFORD_WALL_OFFSET_M,
    oxford_bayer_image,
    write_oxford_run,
    write_oxford_sdk,
)

N1, E1 = REGION_CENTRES["P1"]
RUN_A, RUN_B, RUN_C = "2014-05-19-13-20-57", "2014-06-26-09-53-12", "2014-11-14-16-34-33"


@pytest.fixture(scope="module")
def oxford_raw(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("oxford")
    raw, sdk = root / "raw", root / "robotcar-dataset-sdk"
    write_oxford_sdk(sdk)
    # Northwards into region P1 (its box starts 150 m south of the centre), a second run 1 m to the east,
    # and a third driving the same street southwards.
    write_oxford_run(raw, RUN_A, 1400505657_000000, N1 - 200, E1, 0.0, missing_images=(4,))
    write_oxford_run(raw, RUN_B, 1403776392_000000, N1 - 197, E1 + 1.0, 0.0, street_easting=E1)
    write_oxford_run(raw, RUN_C, 1415982873_000000, N1 - 50, E1, np.pi)
    return raw, sdk


@pytest.fixture(scope="module")
def converted(oxford_raw, tmp_path_factory):
    raw, sdk = oxford_raw
    out = tmp_path_factory.mktemp("oxford_out")
    convert_oxford(raw, out, sdk)
    return read_dataset(out)


def test_oxford_counts_and_sampling(converted):
    assert converted.runs == (RUN_A, RUN_B, RUN_C)
    # 150 m driven, the last 50 m only feed the submaps: samples at 0, 5, ..., 100 m.
    assert [len(converted.run_indices(r)) for r in converted.runs] == [21, 21, 21]
    for run in (RUN_B, RUN_C):
        steps = np.linalg.norm(np.diff(converted.positions(converted.run_indices(run)), axis=0), axis=1)
        assert np.allclose(steps, 5.0)
    assert (Path(converted.root) / "contact_sheet.png").is_file()


def test_oxford_poses_are_utm_with_heading(converted):
    a = [converted.samples[i] for i in converted.run_indices(RUN_A)]
    assert a[0].northing == pytest.approx(N1 - 200, abs=1e-6) and a[0].easting == pytest.approx(E1, abs=1e-6)
    assert a[-1].northing == pytest.approx(N1 - 100, abs=1e-6)
    assert all(abs(s.yaw) < 1e-6 for s in a)
    c = [converted.samples[i] for i in converted.run_indices(RUN_C)]
    assert all(abs(abs(s.yaw) - np.pi) < 1e-6 for s in c)
    assert a[0].height == pytest.approx(60.0)  # height = -down
    assert a[1].timestamp_us - a[0].timestamp_us == 500_000  # 5 m at 10 m/s


def test_oxford_missing_image_is_skipped_and_reported(oxford_raw, tmp_path, capsys):
    raw, sdk = oxford_raw
    ds = convert_oxford(raw, tmp_path / "out", sdk, runs=(RUN_A,))
    text = capsys.readouterr().out
    assert f"{RUN_A}: 1 (stereo/centre image missing)" in text
    assert "less than 50 m of LiDAR ahead" in text and "test region P1:" in text
    second = ds.samples[ds.run_indices(RUN_A)[2]]
    assert second.northing == pytest.approx(N1 - 200 + 12.5)  # the 10 m image is missing: the next one, 12.5 m


def test_oxford_submap_is_cropped_ground_free_and_shows_the_walls(converted):
    for index in converted.run_indices(RUN_B)[::5]:
        cloud = load_cloud(converted.samples[index].cloud)
        assert len(cloud) > 500
        x, y, z = cloud[:, 0], cloud[:, 1], cloud[:, 2]
        assert np.all((x > 0) & (x < 50) & (np.abs(y) < 25) & (np.abs(z) < 25))
        # Between the walls the scanner sees only the road: RANSAC removed all of it.
        assert not np.any(np.abs(y) < OXFORD_WALL_OFFSET_M - 2.0)
        assert z.min() > -OXFORD_INS_ABOVE_GROUND_M - 0.05
        # Run B drives 1 m east of the lane centre: the walls are 11 m to the left (+y) and 9 m to the right.
        left, right = y > 0, y < 0
        assert np.allclose(y[left], OXFORD_WALL_OFFSET_M + 1.0, atol=0.05)
        assert np.allclose(y[right], -(OXFORD_WALL_OFFSET_M - 1.0), atol=0.05)
        assert x.max() > 40  # accumulated along the next 50 m


def test_oxford_image_demosaiced_undistorted_resized(converted):
    sample = converted.samples[converted.run_indices(RUN_A)[3]]
    image = load_image(sample.image).astype(np.float64)
    c = converted.header.calibration
    assert image.shape == (240, 320, 3) and (c.image_width, c.image_height) == (320, 240)
    fx, fy, cx, cy = OXFORD_PINHOLE
    assert (c.fx, c.cx, c.fy, c.cy) == pytest.approx((fx / 64, cx / 64, fy / 48, cy / 48))
    K = c.intrinsics_matrix(320, 240)
    v, u = np.mgrid[0:240, 0:320]
    expected_red = 128 + 100 * (u - K[0, 2]) / K[0, 0]
    expected_green = 128 + 100 * (v - K[1, 2]) / K[1, 1]
    interior = (slice(20, -20), slice(20, -20))
    assert np.abs(image[..., 0][interior] - expected_red[interior]).max() < 6
    assert np.abs(image[..., 1][interior] - expected_green[interior]).max() < 6
    assert np.abs(image[..., 2][interior] - 60).max() < 2


def test_oxford_lidar_projects_walls_to_the_image_sides(converted):
    """The extrinsic chain (cloud frame -> INS -> vehicle -> pinhole): left-wall points land in the left
    half of the image, right-wall points in the right half, and everything projected is in front."""
    sample = converted.samples[converted.run_indices(RUN_B)[5]]
    cloud = load_cloud(sample.cloud)
    uv, depth, inside = converted.header.calibration.project(cloud)
    assert inside.sum() > 50
    left, right = inside & (cloud[:, 1] > 0), inside & (cloud[:, 1] < 0)
    assert np.all(uv[left, 0] < 160) and np.all(uv[right, 0] > 160)
    assert np.all(depth[inside] > 0)


def test_oxford_split_and_positives_with_yaw_rule(converted):
    train, test = train_test_split(converted)
    inside = converted.positions(test)
    assert len(test) > 0 and np.all(inside[:, 0] >= N1 - 150)
    assert np.all(converted.positions(train)[:, 0] < N1 - 150)
    h = converted.header
    assert h.eval == EVAL
    a, b, c = (converted.run_indices(r) for r in (RUN_A, RUN_B, RUN_C))
    pos_ab = positives(converted.positions(a), converted.yaws(a), converted.positions(b), converted.yaws(b), h.eval)
    assert all(len(p) > 0 for p in pos_ab)
    pos_ac = positives(converted.positions(a), converted.yaws(a), converted.positions(c), converted.yaws(c), h.eval)
    assert all(len(p) == 0 for p in pos_ac)  # same street, opposite heading


def test_oxford_sdk_readers(oxford_raw):
    raw, sdk = oxford_raw
    ins = read_ins(raw / RUN_A / "gps" / "ins.csv")
    assert len(ins.timestamps) == 301 and ins.positions[0, 0] == pytest.approx(N1 - 200)
    model = read_camera_model(sdk / "models")
    assert model.lut.shape == (64 * 48, 2) and model.G_camera_image[0, 2] == 1.0
    rgb = demosaic_gbrg(oxford_bayer_image())
    assert rgb.shape == (48, 64, 3) and abs(rgb[24, 32, 2] - 60) <= 1


def test_oxford_missing_or_partial_download_errors(oxford_raw, tmp_path):
    raw, sdk = oxford_raw
    with pytest.raises(DatasetError, match="no run folders"):
        convert_oxford(tmp_path, tmp_path / "out", sdk)
    with pytest.raises(DatasetError, match=r"extrinsics: folder missing"):
        convert_oxford(raw, tmp_path / "out", tmp_path, runs=(RUN_A,))
    partial = tmp_path / "partial"
    write_oxford_run(partial, RUN_A, 1400505657_000000, N1, E1, 0.0, length_m=20.0)
    (partial / RUN_A / "lms_front.timestamps").unlink()
    with pytest.raises(DatasetError, match=r"lms_front.timestamps: file missing"):
        convert_oxford(partial, tmp_path / "out", sdk)
    (partial / RUN_A / "gps" / "ins.csv").write_text("timestamp,northing\n1,2\n")
    with pytest.raises(DatasetError, match=r"ins.csv:1: missing column\(s\) easting, down, roll, pitch, yaw"):
        read_ins(partial / RUN_A / "gps" / "ins.csv")


def test_oxford_cli(oxford_raw, tmp_path):
    raw, sdk = oxford_raw
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["oxford", str(raw), str(tmp_path / "o"), "--sdk", str(sdk), "--runs", RUN_C])
    assert cli.run(args) == 0
    assert read_dataset(tmp_path / "o").runs == (RUN_C,)
