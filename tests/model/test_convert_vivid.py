"""ViViD++: the converter on tiny ROS1 driving bags written like the dataset's (read without ROS)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pytest

from model.convert import cli
from model.convert.vivid import EVAL, convert_vivid, latlon_to_utm, utm_zone
from model.data.format import load_cloud, load_image, read_dataset
from model.data.geometry import positives, query_database, train_test_split
from model.errors import DatasetError
from tests.model.fixtures_raw import VIVID_EXTRINSIC, vivid_scan, write_vivid_bag

START = {"campus_day1": 1621838918_000000000, "campus_day2": 1621925318_000000000, "campus_night": 1621968518_000000000}
LAT, LON = 36.3700, 127.3600  # KAIST campus, UTM zone 52


def test_utm_projection_on_the_equator_and_a_meridian():
    north, east = latlon_to_utm(np.array([0.0]), np.array([129.0]), 52)
    assert (north[0], east[0]) == pytest.approx((0.0, 500000.0), abs=1e-6)
    # One thousandth of a degree of latitude at 37.5 N on the central meridian: 110.987 m of meridian arc,
    # scaled by k0 = 0.9996.
    north, _ = latlon_to_utm(np.array([37.5, 37.501]), np.array([129.0, 129.0]), 52)
    assert north[1] - north[0] == pytest.approx(110.987 * 0.9996, abs=0.01)
    assert utm_zone(127.36) == 52 and utm_zone(-1.26) == 30


@pytest.fixture(scope="module")
def vivid_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("vivid") / "ViViD++"
    for run, start in START.items():
        write_vivid_bag(
            raw / "driving_full" / f"{run}.bag",
            start,
            LAT,
            LON,
            0.0,
            length_m=62.0,
            east_offset_m=1.0 if run.endswith("day2") else 0.0,
        )
    np.savetxt(raw / "extrinsic.txt", VIVID_EXTRINSIC)
    return raw


@pytest.fixture(scope="module")
def converted(vivid_raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("vivid_out")
    convert_vivid(vivid_raw, out, vivid_raw / "extrinsic.txt")
    return read_dataset(out / "train"), read_dataset(out / "eval")


def test_vivid_counts_runs_and_split(converted):
    train, evaluation = converted
    assert train.runs == ("campus_day1",)
    assert evaluation.runs == ("campus_day1", "campus_day2", "campus_night")
    # 62 m at 10 m/s, an image every 0.1 s: samples every 5 m from 0 to 60 m.
    assert [len(evaluation.run_indices(r)) for r in evaluation.runs] == [13, 13, 13]
    assert len(train) == 13 and train.header.test_regions == ()
    _, test = train_test_split(evaluation)
    assert len(test) == len(evaluation)  # every evaluation sample is a query candidate
    assert {s.condition for s in evaluation.samples} == {"day1", "day2", "night"}
    assert evaluation.header.eval_pairs == (("campus_day1", "campus_day2"), ("campus_night", "campus_day2"))
    assert train.header.eval_pairs == ()
    for directory in (train.root, evaluation.root):
        assert (Path(directory) / "contact_sheet.png").is_file()


def test_vivid_poses_from_gps_in_utm(converted):
    _, evaluation = converted
    day1 = [evaluation.samples[i] for i in evaluation.run_indices("campus_day1")]
    north0, east0 = latlon_to_utm(np.array([LAT]), np.array([LON]), 52)
    assert (day1[0].northing, day1[0].easting) == pytest.approx((north0[0], east0[0]), abs=1e-3)
    steps = np.linalg.norm(np.diff([[s.northing, s.easting] for s in day1], axis=0), axis=1)
    # The first image at or past every 5 m of travel: 5 m apart, give or take one image spacing (1 m) and the
    # fixture's approximate metres per degree.
    assert np.all((steps > 4.95) & (steps < 6.05)) and abs(np.mean(steps) - 5.0) < 0.1
    # Driving north; UTM grid north differs from true north by the meridian convergence (~ -1 deg here).
    convergence = np.radians(LON - 129.0) * np.sin(np.radians(LAT))
    assert all(abs(s.yaw - (-convergence)) < 0.02 for s in day1)
    assert day1[0].height == pytest.approx(30.0)
    # Header stamps (the sensor clock), not the bag's record times 20 ms later.
    assert all((s.timestamp_us * 1000 - START["campus_day1"]) % 100_000_000 == 0 for s in day1)


def test_vivid_image_rotated_undistorted_resized(converted):
    _, evaluation = converted
    image = load_image(evaluation.samples[0].image).astype(np.float64)
    assert image.shape == (360, 640, 3)
    # The recorded image has its red quadrant top-left; the camera is upside down, so it is bottom-right.
    assert image[280, 500, 0] > 180 and image[280, 500, 1] < 80
    assert abs(image[80, 140, 0] - 90) < 15
    c = evaluation.header.calibration
    assert (c.image_width, c.image_height) == (640, 360) and c.fx == pytest.approx(930.2304004161798 / 1280)


def test_vivid_cloud_is_the_nearest_ouster_scan(converted):
    _, evaluation = converted
    sample = evaluation.samples[evaluation.run_indices("campus_day2")[4]]
    frame = round((sample.timestamp_us * 1000 - START["campus_day2"]) / 100_000_000)
    assert np.allclose(load_cloud(sample.cloud), vivid_scan(frame), atol=1e-6)
    assert np.allclose(evaluation.header.calibration.extrinsic(), VIVID_EXTRINSIC)


def test_vivid_positives_day1_to_day2_and_night_to_day2(converted):
    _, evaluation = converted
    assert evaluation.header.eval == EVAL and EVAL.positive_m == 25.0
    for query_run in ("campus_day1", "campus_night"):
        queries, database = query_database(evaluation, query_run, "campus_day2")
        pos = positives(
            evaluation.positions(queries),
            evaluation.yaws(queries),
            evaluation.positions(database),
            evaluation.yaws(database),
            EVAL,
        )
        assert all(len(p) > 0 for p in pos)
        nearest = [evaluation.samples[database[p[0]]] for p in pos]
        assert all(abs(n.northing - evaluation.samples[q].northing) < 25 for n, q in zip(nearest, queries))


def test_vivid_train_files_are_links_to_the_eval_files(converted):
    train, evaluation = converted
    for s in train.samples[:3]:
        twin = evaluation.root / "runs" / s.run / "images" / s.image.name
        assert os.path.samefile(s.image, twin)


def test_vivid_missing_or_partial_download_errors(vivid_raw, tmp_path):
    with pytest.raises(DatasetError, match="no driving bags"):
        convert_vivid(tmp_path, tmp_path / "out", vivid_raw / "extrinsic.txt")
    partial = tmp_path / "partial" / "driving_full"
    partial.mkdir(parents=True)
    os.link(vivid_raw / "driving_full" / "campus_day1.bag", partial / "city_day1.bag")
    with pytest.raises(DatasetError, match=r"city_day2.bag"):
        convert_vivid(partial.parent, tmp_path / "out", vivid_raw / "extrinsic.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match="rigid"):
        convert_vivid(vivid_raw, tmp_path / "out", bad)
    with pytest.raises(DatasetError, match="no '/velodyne_points' topic"):
        convert_vivid(vivid_raw, tmp_path / "out", vivid_raw / "extrinsic.txt", lidar_topic="/velodyne_points")


def test_vivid_cli_requires_extrinsic(vivid_raw, tmp_path):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["vivid", str(vivid_raw), str(tmp_path / "o")])
    args = parser.parse_args(
        ["vivid", str(vivid_raw), str(tmp_path / "o"), "--extrinsic", str(vivid_raw / "extrinsic.txt")]
    )
    assert args.extrinsic == vivid_raw / "extrinsic.txt" and args.lidar_topic is None
