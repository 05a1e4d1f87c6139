"""nuScenes: the converter on a tiny download written in the devkit's layout (tables, samples/, sweeps/)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from model.convert import cli
from model.convert.nuscenes import convert_nuscenes, read_regions
from model.data.format import Region, load_cloud, load_image, read_dataset
from model.data.geometry import positives, query_database, train_test_split
from model.errors import DatasetError
from tests.model.fixtures_raw import NUSCENES_RIGS, NuScenesWriter, legs_trajectory, nuscenes_intrinsics

VERSION = "v1.0-mini"
LOG_A, LOG_B = "n008-2018-08-01-15-16-36-0400", "n008-2018-09-18-14-35-12-0400"  # Boston, two cars
LOG_C = "n015-2018-07-24-11-22-45+0800"  # Singapore
N0, E0 = 1200.0, 400.0  # where the Boston street starts in the map frame
STREET = Region("north_street", N0 + 20, N0 + 50, E0 - 10, E0 + 10)


def _street(north: float, east: float, heading: float, length: float, stationary: int = 0):
    xy, yaw = legs_trajectory([(heading, length)], 5.0)  # 10 m/s at 2 Hz
    xy = np.concatenate([np.zeros((stationary, 2)), xy]) + np.array([north, east])
    return xy, np.concatenate([np.full(stationary, heading), yaw])


@pytest.fixture(scope="module")
def nuscenes_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("nuscenes") / "nuscenes"
    w = NuScenesWriter(raw, VERSION)
    a = w.add_log(LOG_A, "boston-seaport")
    # North along the street (standing still for the first three samples), then east at night.
    w.add_scene(
        a, "scene-0001", "Parked cars, peds", *_street(N0, E0, 0.0, 60.0, 2), 1533151000_000000, missing_scans=(5,)
    )
    w.add_scene(a, "scene-0002", "Night, turn right", *_street(N0 + 60, E0, np.pi / 2, 40.0), 1533151100_000000,
                without_camera=(2,), seed=1)  # fmt: skip
    b = w.add_log(LOG_B, "boston-seaport")
    w.add_scene(
        b, "scene-0003", "Rain, construction", *_street(N0, E0 + 1, 0.0, 60.0), 1537295700_000000, "car2", seed=2
    )
    c = w.add_log(LOG_C, "singapore-onenorth")
    w.add_scene(c, "scene-0004", "Wait at intersection", *_street(500.0, 900.0, 0.7, 30.0), 1532402927_000000, seed=3)
    w.save()
    return raw


@pytest.fixture(scope="module")
def converted(nuscenes_raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("nuscenes_out")
    return out, convert_nuscenes(nuscenes_raw, out, regions=[("boston-seaport", STREET)])


# --------------------------------------------------------------------------------------------- the devkit's chain


def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    w, x, y, z = np.array([w, x, y, z]) / np.linalg.norm([w, x, y, z])
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def transform(row: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(*row["rotation"])
    T[:3, 3] = row["translation"]
    return T


def tables(raw: Path) -> dict[str, dict[str, dict]]:
    names = ("sensor", "calibrated_sensor", "sample_data", "ego_pose")
    return {n: {r["token"]: r for r in json.loads((raw / VERSION / f"{n}.json").read_text())} for n in names}


def key_frame(t: dict, sample_token: str, channel: str) -> dict:
    sensor = next(k for k, r in t["sensor"].items() if r["channel"] == channel)
    return next(
        sd
        for sd in t["sample_data"].values()
        if sd["sample_token"] == sample_token
        and sd["is_key_frame"]
        and t["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"] == sensor
    )


def devkit_projection(raw: Path, t: dict, lidar_timestamp: int):
    """map_pointcloud_to_image's chain for the sample whose LIDAR_TOP key frame has this timestamp: point in
    LIDAR_TOP -> ego (lidar time) -> global -> ego (camera time) -> CAM_FRONT -> intrinsics. Returns the raw
    points, their pixels, depths and the camera's K."""
    lidar = next(sd for sd in t["sample_data"].values() if sd["timestamp"] == lidar_timestamp and sd["is_key_frame"])
    camera = key_frame(t, lidar["sample_token"], "CAM_FRONT")
    points = np.fromfile(raw / lidar["filename"], dtype=np.float32).reshape(-1, 5)
    chain = (
        np.linalg.inv(transform(t["calibrated_sensor"][camera["calibrated_sensor_token"]]))
        @ np.linalg.inv(transform(t["ego_pose"][camera["ego_pose_token"]]))
        @ transform(t["ego_pose"][lidar["ego_pose_token"]])
        @ transform(t["calibrated_sensor"][lidar["calibrated_sensor_token"]])
    )
    cam = points[:, :3].astype(np.float64) @ chain[:3, :3].T + chain[:3, 3]
    K = np.array(t["calibrated_sensor"][camera["calibrated_sensor_token"]]["camera_intrinsic"])
    pix = cam @ K.T
    return points, pix[:, :2] / pix[:, 2:3], cam[:, 2], K


# --------------------------------------------------------------------------------------------- conversion


def test_nuscenes_one_dataset_per_location_with_the_logs_as_runs(converted):
    out, datasets = converted
    assert sorted(datasets) == ["boston-seaport", "singapore-onenorth"]
    boston, singapore = read_dataset(out / "boston-seaport"), read_dataset(out / "singapore-onenorth")
    assert boston.runs == (LOG_A, LOG_B) and singapore.runs == (LOG_C,)
    # A: 60 m north then 40 m east, a sample every 5 m (the stationary start once, the sample without a scan
    # and the one without a camera image shifted to the next); B: 60 m; C: 30 m.
    assert [len(boston.run_indices(r)) for r in boston.runs] == [19, 13]
    assert len(singapore) == 7
    for dataset in (boston, singapore):
        for run in dataset.runs:
            steps = np.linalg.norm(np.diff(dataset.positions(dataset.run_indices(run)), axis=0), axis=1)
            assert np.all(steps > 4.0)
        assert (Path(dataset.root) / "contact_sheet.png").is_file()
    assert {s.condition for s in boston.samples} == {"day", "night", "rain"}
    assert boston.header.test_regions == (STREET,) and singapore.header.test_regions == ()
    assert boston.header.eval.positive_m == 20.0 and boston.header.eval.yaw_rad == 0.5


def test_nuscenes_skipped_frames_are_reported(nuscenes_raw, tmp_path, capsys):
    convert_nuscenes(nuscenes_raw, tmp_path / "out", locations=("boston-seaport",))
    text = capsys.readouterr().out
    assert f"{LOG_A}: 1 (LIDAR_TOP scan missing)" in text
    assert f"{LOG_A}: 1 (no CAM_FRONT key frame)" in text
    assert "no test regions" in text
    assert not (tmp_path / "out" / "singapore-onenorth").exists()


def test_nuscenes_poses_are_the_lidar_at_its_key_frame(nuscenes_raw, converted):
    out, _ = converted
    boston = read_dataset(out / "boston-seaport")
    t = tables(nuscenes_raw)
    for sample in boston.samples:
        lidar = next(sd for sd in t["sample_data"].values() if sd["timestamp"] == sample.timestamp_us)
        pose = transform(t["ego_pose"][lidar["ego_pose_token"]]) @ transform(
            t["calibrated_sensor"][lidar["calibrated_sensor_token"]]
        )
        assert (sample.northing, sample.easting, sample.height) == pytest.approx(
            (pose[1, 3], pose[0, 3], pose[2, 3]), abs=1e-6
        )
    first = boston.samples[0]
    assert (first.northing, first.easting) == pytest.approx((N0 + 0.943713, E0), abs=1e-6)  # LiDAR 0.94 m ahead
    assert first.height == pytest.approx(1.84023, abs=1e-6) and first.yaw == pytest.approx(0.0, abs=1e-9)
    east = [s for s in boston.samples if s.condition == "night"]
    assert east and all(s.yaw == pytest.approx(np.pi / 2) for s in east)


def test_nuscenes_projection_equals_the_devkit_chain(nuscenes_raw, converted):
    """The header calibration on the written cloud gives the pixels of the devkit's chain through both ego
    poses: exactly for the reference car, through K_ref K_own^-1 for the car with other intrinsics (whose
    images are resampled into the reference camera)."""
    out, _ = converted
    boston = read_dataset(out / "boston-seaport")
    calib = boston.header.calibration
    K_ref = calib.intrinsics_matrix(calib.image_width, calib.image_height)
    assert np.allclose(K_ref, nuscenes_intrinsics("car1"))
    t = tables(nuscenes_raw)
    for sample in boston.samples:
        points, uv_devkit, depth, K_own = devkit_projection(nuscenes_raw, t, sample.timestamp_us)
        cloud = load_cloud(sample.cloud)
        assert len(cloud) == len(points) == 300  # the key frame, not the 90-point sweep
        assert np.allclose(cloud[:, 3], points[:, 3])  # intensity kept
        uv, ours_depth, _ = calib.project(cloud)
        front = depth > 1.0
        expected = (np.c_[uv_devkit, np.ones(len(uv_devkit))] @ (K_ref @ np.linalg.inv(K_own)).T)[:, :2]
        assert np.allclose(uv[front], expected[front], atol=1e-3)
        assert np.allclose(ours_depth, depth, atol=1e-4)
    # The cloud frame is x forward, y left, z up: the street's ground lies 1.73 m below the LiDAR.
    cloud = load_cloud(boston.samples[0].cloud)
    ground = np.abs(cloud[:, 2] + 1.73) < 0.05
    assert ground.mean() > 0.3 and np.all(cloud[ground, 0] > 2.5)


def test_nuscenes_images_are_the_front_camera_in_the_reference_pinhole(converted):
    out, _ = converted
    boston = read_dataset(out / "boston-seaport")
    calib = boston.header.calibration
    K_ref = calib.intrinsics_matrix(calib.image_width, calib.image_height)
    ray_x = (np.arange(calib.image_width) - K_ref[0, 2]) / K_ref[0, 0]
    for run in boston.runs:
        image = load_image(boston.samples[boston.run_indices(run)[3]].image).astype(np.float64)
        assert image.shape == (calib.image_height, calib.image_width, 3)
        assert abs(image[..., 2].mean() - 60) < 6  # the front camera's image, not CAM_BACK's blue one
        row = image[calib.image_height // 2, 3:-3, 0]
        assert np.allclose(row, np.clip(128 + 100 * ray_x[3:-3], 0, 255), atol=8)  # red encodes K_ref's rays
    assert boston.samples[0].image.suffix == ".jpg"


def test_nuscenes_regions_split_and_positives_across_logs(converted):
    out, _ = converted
    boston = read_dataset(out / "boston-seaport")
    train, test = train_test_split(boston)
    assert len(test) and len(train) + len(test) == len(boston)
    queries, database = query_database(boston, LOG_B, LOG_A)
    assert len(queries) == 6  # B's LiDAR at 20.9, 25.9, ..., 45.9 m of the street
    found = positives(
        boston.positions(queries),
        boston.yaws(queries),
        boston.positions(database),
        boston.yaws(database),
        boston.header.eval,
    )
    assert all(len(p) for p in found)
    for q, p in zip(queries, found):
        distance = np.linalg.norm(boston.positions(database[p]) - boston.positions([q]), axis=1)
        assert np.all(distance < 20.0)


# --------------------------------------------------------------------------------------------- bad input


def tiny(root: Path, version: str = VERSION) -> Path:
    w = NuScenesWriter(root, version)
    w.add_scene(w.add_log(LOG_A, "boston-seaport"), "scene-0001", "", *_street(N0, E0, 0.0, 15.0), 1533151000_000000)
    w.save()
    return root


def _edit(path: Path, change) -> None:
    rows = json.loads(path.read_text())
    path.write_text(json.dumps(change(rows)))


def test_nuscenes_missing_or_broken_tables(tmp_path):
    raw = tiny(tmp_path / "raw")
    (raw / VERSION / "ego_pose.json").rename(tmp_path / "ego_pose.json")
    with pytest.raises(DatasetError, match=r"v1.0-mini/ego_pose.json: file missing; expected the nuScenes ego_pose"):
        convert_nuscenes(raw, tmp_path / "out")
    (tmp_path / "ego_pose.json").rename(raw / VERSION / "ego_pose.json")
    (raw / VERSION / "scene.json").write_text('[{"token": "x",\n')
    with pytest.raises(DatasetError, match=r"scene.json:2: invalid JSON"):
        convert_nuscenes(raw, tmp_path / "out")

    raw = tiny(tmp_path / "raw2")
    _edit(
        raw / VERSION / "calibrated_sensor.json", lambda rows: [{k: v for k, v in rows[0].items() if k != "rotation"}]
    )
    with pytest.raises(DatasetError, match=r"calibrated_sensor.json: row 1 has no rotation"):
        convert_nuscenes(raw, tmp_path / "out")


def test_nuscenes_channels_come_from_the_sensor_table(tmp_path):
    raw = tiny(tmp_path / "raw")
    _edit(
        raw / VERSION / "sensor.json",
        lambda rows: [dict(r, channel="CAM_FRONT_LEFT") if r["channel"] == "CAM_FRONT" else r for r in rows],
    )
    with pytest.raises(
        DatasetError, match=r"sensor.json: no sensor with channel 'CAM_FRONT' \(found CAM_BACK, CAM_FRONT_LEFT"
    ):
        convert_nuscenes(raw, tmp_path / "out")
    raw = tiny(tmp_path / "raw2")
    lidar = next(
        r["token"] for r in json.loads((raw / VERSION / "sensor.json").read_text()) if r["channel"] == "LIDAR_TOP"
    )
    _edit(raw / VERSION / "calibrated_sensor.json", lambda rows: [r for r in rows if r["sensor_token"] != lidar])
    with pytest.raises(DatasetError, match=r"calibrated_sensor.json: no row for the LIDAR_TOP sensor"):
        convert_nuscenes(raw, tmp_path / "out")


def test_nuscenes_key_frame_without_ego_pose_or_with_a_bad_scan(tmp_path):
    raw = tiny(tmp_path / "raw")
    sd = json.loads((raw / VERSION / "sample_data.json").read_text())
    first = next(r for r in sd if r["filename"].startswith("samples/LIDAR_TOP"))
    _edit(raw / VERSION / "ego_pose.json", lambda rows: [r for r in rows if r["token"] != first["ego_pose_token"]])
    with pytest.raises(
        DatasetError, match=rf"sample_data.json: row {first['token']}: ego_pose_token '\w+' is not in ego_pose.json"
    ):
        convert_nuscenes(raw, tmp_path / "out")
    raw = tiny(tmp_path / "raw2")
    with (raw / first["filename"]).open("ab") as fh:
        fh.write(b"\0\0\0\0")
    with pytest.raises(DatasetError, match=r"__LIDAR_TOP__\d+.pcd.bin: 1501 float32 values, not \(x, y, z, intensity"):
        convert_nuscenes(raw, tmp_path / "out")


def test_nuscenes_version_location_and_regions_errors(tmp_path):
    with pytest.raises(
        DatasetError, match=r"expected one table folder such as v1.0-mini/ holding scene.json, found none"
    ):
        convert_nuscenes(tmp_path, tmp_path / "out")
    raw = tiny(tmp_path / "raw")
    tiny(raw, "v1.0-test")
    with pytest.raises(DatasetError, match=r"several \(v1.0-mini, v1.0-test\): pass --version"):
        convert_nuscenes(raw, tmp_path / "out")
    with pytest.raises(DatasetError, match=r"log.json: no log at location 'mars' \(found boston-seaport\)"):
        convert_nuscenes(raw, tmp_path / "out", version=VERSION, locations=("mars",))
    with pytest.raises(DatasetError, match=r"no log at location 'singapore-onenorth'"):
        convert_nuscenes(raw, tmp_path / "out", version=VERSION, regions=[("singapore-onenorth", STREET)])
    path = tmp_path / "regions.yaml"
    path.write_text(
        "- {location: boston-seaport, name: a, northing: 10, easting: -5, half_size_m: 20}\n"
        "- {northing: 3, easting: 4}\n"
    )
    (loc, a), (none, b) = read_regions(path)
    assert loc == "boston-seaport" and (a.northing_min, a.easting_max) == (-10.0, 15.0)
    assert none is None and (b.northing_max, b.easting_min) == (53.0, -46.0)
    path.write_text("- {location: boston-seaport, northing: x}\n")
    with pytest.raises(DatasetError, match=r"regions\.yaml: entry 1"):
        read_regions(path)


def test_nuscenes_cli(nuscenes_raw, tmp_path):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    regions = tmp_path / "regions.yaml"
    regions.write_text(
        yaml.safe_dump(
            [{"location": "boston-seaport", "name": "s", "northing": N0 + 35, "easting": E0, "half_size_m": 15}]
        )
    )
    args = parser.parse_args(
        [
            *("nuscenes", str(nuscenes_raw), str(tmp_path / "out"), "--location", "boston-seaport"),
            *("--regions", str(regions), "--step-m", "10", "--yaw-rad", "0"),
        ]
    )
    assert cli.run(args) == 0
    ds = read_dataset(tmp_path / "out" / "boston-seaport")
    assert ds.header.test_regions[0].name == "s" and ds.header.eval.yaw_rad is None
    assert len(ds.run_indices(LOG_B)) == 7  # every 10 m of 60 m
    assert NUSCENES_RIGS["car1"]["K"][0][0] * 0.1 == pytest.approx(ds.header.calibration.fx * 160)


def test_nuscenes_location_without_usable_samples(tmp_path, capsys):
    raw = tmp_path / "raw"
    w = NuScenesWriter(raw, VERSION)
    w.add_scene(w.add_log(LOG_A, "boston-seaport"), "scene-0001", "", *_street(N0, E0, 0.0, 15.0), 1533151000_000000)
    w.add_scene(
        w.add_log(LOG_C, "singapore-onenorth"), "scene-0002", "", *_street(0.0, 0.0, 0.0, 10.0), 1532402927_000000
    )
    w.save()
    for scan in (raw / "samples" / "LIDAR_TOP").glob(f"{LOG_C}__*"):
        scan.unlink()  # its blobs not downloaded
    assert sorted(convert_nuscenes(raw, tmp_path / "out")) == ["boston-seaport"]
    assert "nuscenes-singapore-onenorth: no usable CAM_FRONT + LIDAR_TOP sample at location" in capsys.readouterr().out
    with pytest.raises(DatasetError, match=r"'singapore-onenorth' \(3 samples skipped\)"):
        convert_nuscenes(raw, tmp_path / "out2", locations=("singapore-onenorth",))
