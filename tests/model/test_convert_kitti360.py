"""KITTI-360: the converter on a tiny download in the documentation's layout (LIP-Loc's drives and protocol)."""

from __future__ import annotations

import argparse
import contextlib
from datetime import UTC
from pathlib import Path

import numpy as np
import pytest

from model.convert import cli
from model.convert.kitti360 import convert_kitti360, drive_id
from model.data.format import load_cloud, load_image, read_dataset
from model.data.geometry import positives, query_database, train_test_split
from model.errors import DatasetError
from tests.model.fixtures_raw import (
    KITTI360_ORIGIN,
    KITTI360_START,
    kitti360_scaled_p_rect,
    legs_trajectory,
    write_kitti360_calibration,
    write_kitti360_drive,
)

LOOP = [(0.0, 40.0), (np.pi / 2, 40.0), (np.pi, 40.0), (-np.pi / 2, 40.0)]  # a 160 m block, 1 m per frame


@pytest.fixture(scope="module")
def kitti360_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("kitti360") / "KITTI-360"
    write_kitti360_calibration(raw)
    write_kitti360_drive(raw, "0000", *legs_trajectory(LOOP, 1.0), missing_scans=(23,))
    write_kitti360_drive(raw, "0003", *legs_trajectory([(0.5, 60.0)], 1.5), first_pose=0, seed=1)
    write_kitti360_drive(raw, "0004", *legs_trajectory([(2.0, 30.0)], 1.0), timestamps=False, seed=2)
    return raw


@pytest.fixture(scope="module")
def converted(kitti360_raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti360_out")
    convert_kitti360(kitti360_raw, out, ("3", "0004"), ("0000",))
    return read_dataset(out / "train"), read_dataset(out / "eval")


def read_keyed(path: Path) -> dict[str, np.ndarray]:
    values = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        with contextlib.suppress(ValueError):  # calib_time
            values[key] = np.array(rest.split(), dtype=np.float64)
    return values


def test_kitti360_train_and_eval_datasets(converted):
    train, evaluation = converted
    assert train.runs == ("0003", "0004") and train.header.test_regions == () and train.header.eval_pairs == ()
    assert evaluation.runs == ("0000", "0000_query")
    assert evaluation.header.eval_pairs == (("0000_query", "0000"),)
    # 0003: 60 m every 5 m; 0004: 27 m with a pose (frames 0-2 have none); 0000: the posed 157 m of the block.
    assert [len(train.run_indices(r)) for r in train.runs] == [13, 6]
    assert [len(evaluation.run_indices(r)) for r in evaluation.runs] == [32, 31]
    _, test = train_test_split(evaluation, ["0000_query"])
    assert len(test) == len(evaluation.run_indices("0000_query"))  # every query sample is a query
    assert evaluation.header.eval.positive_m == 20.0 and evaluation.header.eval.yaw_rad is None
    for dataset in converted:
        assert (Path(dataset.root) / "contact_sheet.png").is_file()


def test_kitti360_poses_are_the_imu_in_the_world_frame(converted):
    train, evaluation = converted
    n0, e0, h0 = KITTI360_ORIGIN
    first = evaluation.samples[0]
    assert first.cloud.name == "0000000003.bin"  # the first frame with a pose
    assert (first.northing, first.easting, first.height, first.yaw) == pytest.approx((n0 + 3, e0, h0, 0.0))
    s = train.samples[train.run_indices("0003")[2]]
    # the first frame at or past 10 m of a drive with a frame every 1.5 m
    assert (s.northing - n0, s.easting - e0) == pytest.approx((10.5 * np.cos(0.5), 10.5 * np.sin(0.5)), abs=1e-6)
    assert s.yaw == pytest.approx(0.5)
    west = [s for s in evaluation.samples if s.run == "0000" and int(s.cloud.stem) > 120]  # the block's last leg
    assert len(west) == 8 and all(s.yaw == pytest.approx(-np.pi / 2) for s in west)
    # timestamps.txt (nanoseconds, read as UTC) where the drive has one, else 10 Hz from frame 0
    second = int(KITTI360_START.replace(tzinfo=UTC, microsecond=0).timestamp())
    assert first.timestamp_us == second * 1_000_000 + 950_000 + 300_000  # frame 3; .949999872 s -> .950000 s
    assert [train.samples[i].timestamp_us for i in train.run_indices("0004")][:2] == [300_000, 800_000]


def test_kitti360_projection_equals_p_rect_r_rect_inverse_cam_to_velo(kitti360_raw, converted):
    _, evaluation = converted
    calib = evaluation.header.calibration
    keyed = read_keyed(kitti360_raw / "calibration" / "perspective.txt")
    P, R = keyed["P_rect_00"].reshape(3, 4), np.eye(4)
    R[:3, :3] = keyed["R_rect_00"].reshape(3, 3)
    cam_to_velo = np.eye(4)
    cam_to_velo[:3] = np.loadtxt(kitti360_raw / "calibration" / "calib_cam_to_velo.txt").reshape(3, 4)
    sample = evaluation.samples[5]
    raw_scan = np.fromfile(
        kitti360_raw / "data_3d_raw" / "2013_05_28_drive_0000_sync" / "velodyne_points" / "data" / sample.cloud.name,
        dtype=np.float32,
    ).reshape(-1, 4)
    cloud = load_cloud(sample.cloud)
    assert np.array_equal(cloud, raw_scan)  # the scans are copied as published
    pix = np.c_[raw_scan[:, :3], np.ones(len(raw_scan))].astype(np.float64) @ (P @ R @ np.linalg.inv(cam_to_velo)).T
    uv, _, inside = calib.project(cloud)
    front = pix[:, 2] > 1
    assert np.allclose(uv[front], pix[front, :2] / pix[front, 2:3], atol=1e-6)
    assert inside.sum() > 50
    assert calib.extrinsic()[2, 0] > 0.99  # the Velodyne's x axis is the camera's optical axis
    assert (calib.image_width, calib.image_height) == (176, 47)
    assert calib.fx * 176 == pytest.approx(kitti360_scaled_p_rect()[0, 0])
    image = load_image(sample.image)
    assert image.shape == (47, 176, 3)


def test_kitti360_unposed_and_incomplete_frames_are_reported(kitti360_raw, tmp_path, capsys):
    convert_kitti360(kitti360_raw, tmp_path / "out", ("0004",), ("0000",))
    text = capsys.readouterr().out
    assert "0000: 3 (no pose in poses.txt)" in text and "0004: 3 (no pose in poses.txt)" in text
    assert "0000: 1 (velodyne_points/data bin missing)" in text
    ds = read_dataset(tmp_path / "out" / "eval")
    frames = [int(ds.samples[i].cloud.stem) for i in ds.run_indices("0000")]
    assert 23 not in frames and 24 in frames  # frame 23 (20 m past the first pose at frame 3) has no scan


def test_kitti360_queries_find_the_database_within_20_m(converted):
    _, evaluation = converted
    queries, database = query_database(evaluation, "0000_query", "0000")
    found = positives(
        evaluation.positions(queries),
        evaluation.yaws(queries),
        evaluation.positions(database),
        evaluation.yaws(database),
        evaluation.header.eval,
    )
    assert len(queries) == 31 and all(len(p) >= 3 for p in found)


def test_kitti360_bad_input(kitti360_raw, tmp_path):
    with pytest.raises(DatasetError, match=r"drive\(s\) 0000 given for both training and testing"):
        convert_kitti360(kitti360_raw, tmp_path / "out", ("0000",), ("0",))
    with pytest.raises(DatasetError, match=r"2013_05_28_drive_0005_sync/image_00/data_rect: folder missing"):
        convert_kitti360(kitti360_raw, tmp_path / "out", ("0005",), ())
    with pytest.raises(DatasetError, match=r"drive 'x7': expected a number"):
        drive_id("x7")
    assert drive_id("2013_05_28_drive_0010_sync") == "0010" and drive_id("9") == "0009"

    raw = tmp_path / "raw"
    write_kitti360_calibration(raw)
    write_kitti360_drive(raw, "0000", *legs_trajectory([(0.0, 20.0)], 1.0))
    perspective = raw / "calibration" / "perspective.txt"
    text = perspective.read_text()
    perspective.write_text("\n".join(line for line in text.splitlines() if not line.startswith("P_rect_00")))
    with pytest.raises(DatasetError, match=r"calibration/perspective.txt: no P_rect_00 line"):
        convert_kitti360(raw, tmp_path / "out", (), ("0000",))
    perspective.write_text(text.replace("R_rect_00: ", "R_rect_00: 1.0 "))
    with pytest.raises(DatasetError, match=r"perspective.txt:\d+: R_rect_00 has 10 numbers, expected 9"):
        convert_kitti360(raw, tmp_path / "out", (), ("0000",))
    perspective.write_text(text)
    (raw / "calibration" / "calib_cam_to_velo.txt").unlink()
    with pytest.raises(DatasetError, match=r"calib_cam_to_velo.txt: file missing"):
        convert_kitti360(raw, tmp_path / "out", (), ("0000",))
    write_kitti360_calibration(raw)
    poses = raw / "data_poses" / "2013_05_28_drive_0000_sync" / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join([lines[0], lines[1].rsplit(" ", 1)[0], *lines[2:]]) + "\n")
    with pytest.raises(DatasetError, match=r"poses.txt:2: expected 13 numbers, got 12"):
        convert_kitti360(raw, tmp_path / "out", (), ("0000",))
    poses.write_text("\n".join([lines[1], lines[0], *lines[2:]]) + "\n")
    with pytest.raises(DatasetError, match=r"poses.txt: frame indices must increase"):
        convert_kitti360(raw, tmp_path / "out", (), ("0000",))
    poses.write_text("\n".join(lines) + "\n")
    stamps = raw / "data_2d_raw" / "2013_05_28_drive_0000_sync" / "image_00" / "timestamps.txt"
    stamps.write_text("2013-05-28 08:46:02.949999872\nyesterday\n")
    with pytest.raises(DatasetError, match=r"timestamps.txt:2: expected 'YYYY-MM-DD hh:mm:ss.fffffffff'"):
        convert_kitti360(raw, tmp_path / "out", (), ("0000",))


def test_kitti360_cli(kitti360_raw, tmp_path):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(
        ["kitti360", str(kitti360_raw), str(tmp_path / "out"), "--train-drives", "3", "--step-m", "10"]
    )
    assert cli.run(args) == 0
    train, evaluation = read_dataset(tmp_path / "out" / "train"), read_dataset(tmp_path / "out" / "eval")
    assert train.runs == ("0003",) and len(train) == 7
    assert evaluation.runs == ("0000", "0000_query")
    args = parser.parse_args(["kitti360", str(kitti360_raw), str(tmp_path / "out2"), "--train-drives"])
    assert cli.run(args) == 0  # no training drives: OUT/eval alone
    assert not (tmp_path / "out2" / "train").exists() and (tmp_path / "out2" / "eval" / "dataset.yaml").is_file()
