"""ViViD++ (driving) -> place datasets, read straight from the ROS1 bags without ROS (`rosbags` package).

The download: RAW/driving_full/{campus,city}_{day1,day2,evening,night}.bag. Topics, as the dataset's own
process_img.py reads them: `/gps` (sensor_msgs/NavSatFix) and `/rs_front_camera1/color/image_raw/compressed`
(sensor_msgs/CompressedImage, 1280 x 720, mounted upside down: rotated by 180 degrees before use); the Ouster
scans are the bag's sensor_msgs/PointCloud2 topic (or --lidar-topic). Times are the message header stamps
(the dataset's note: the bag record times differ from the sensor clocks).

Camera model (process_img.py): K = [[930.2304, 0, 643.8182], [0, 934.8189, 362.8628]], distortion
(k1, k2, p1, p2) = (0.10017, -0.16488, -0.0026228, 0.0023987), for the rotated image; images are undistorted
into the same K and resized (normalised intrinsics unchanged). The LiDAR -> camera transform comes from the
dataset's calibration as a 4 x 4 matrix file (--extrinsic), for that rotated camera.

Positions: GPS latitude/longitude projected to UTM (WGS84, the zone of the first fix); yaw is the heading of
the trajectory (GPS has none) over +-2.5 m of travel. A sample every 5 m at a camera image, with the Ouster scan
nearest in time (within 50 ms). Protocol (docs/reference.md#vivid): train on day1; evaluate day1 -> day2 and
night -> day2 per environment; positives within 25 m. Written as two place datasets: OUT/eval (the day1, day2
and night runs; one test region around each environment, so every sample of a query run is a query; the
evaluation pairs are its header's eval_pairs) and OUT/train (the day1 runs, no test regions, hard links to
OUT/eval's files). Evening runs are not part of the protocol and are not converted.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import struct
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from model.convert.common import (
    Remap,
    Summary,
    enclosing_region,
    finish,
    require_dir,
    require_file,
    sample_by_distance,
    undistort_and_resize,
)
from model.data.format import Calibration, Header, PlaceDataset, Region, Sample, Thresholds, save_cloud
from model.errors import DatasetError

ENVIRONMENTS = ("campus", "city")
CONDITIONS = ("day1", "day2", "evening", "night")
TRAIN_CONDITIONS = ("day1",)
EVAL_CONDITIONS = ("day1", "day2", "night")
EVAL_PAIRS = (("day1", "day2"), ("night", "day2"))  # (query, database), per environment
GPS_TOPIC = "/gps"
CAMERA_TOPIC = "/rs_front_camera1/color/image_raw/compressed"
POINTCLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
IMAGE_RAW_SIZE = (1280, 720)
K = np.array(
    [[930.2304004161798, 0.0, 643.8181772305601], [0.0, 934.8188524214474, 362.86281040664767], [0.0, 0.0, 1.0]]
)
DISTORTION = (0.10017371941383502, -0.16488081864429036, -0.0026228370243790516, 0.002398704902301937)
IMAGE_SIZE = (640, 360)
STEP_M = 5.0
HEADING_BASE_M = 2.5
MAX_SCAN_GAP_S = 0.05
REGION_MARGIN_M = 50.0
TRAIN = Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5)
EVAL = Thresholds(positive_m=25.0)
# sensor_msgs/PointField datatypes -> numpy
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


# --------------------------------------------------------------------------------------------- geodesy


def utm_zone(longitude: float) -> int:
    return int((longitude + 180.0) // 6) + 1


def latlon_to_utm(latitude: np.ndarray, longitude: np.ndarray, zone: int) -> tuple[np.ndarray, np.ndarray]:
    """(northing, easting) in metres: WGS84 transverse Mercator, scale 0.9996, false easting 500 km
    (Snyder 1987, eqs. 8-9 to 8-15; millimetre accuracy within a zone)."""
    a, f, k0 = 6378137.0, 1 / 298.257223563, 0.9996
    e2 = f * (2 - f)
    ep2 = e2 / (1 - e2)
    phi = np.radians(np.asarray(latitude, dtype=np.float64))
    lam = np.radians(np.asarray(longitude, dtype=np.float64))
    lam0 = np.radians((zone - 1) * 6 - 180 + 3)
    n = a / np.sqrt(1 - e2 * np.sin(phi) ** 2)
    t = np.tan(phi) ** 2
    c = ep2 * np.cos(phi) ** 2
    A = np.cos(phi) * (lam - lam0)
    m = a * (
        (1 - e2 / 4 - 3 * e2**2 / 64 - 5 * e2**3 / 256) * phi
        - (3 * e2 / 8 + 3 * e2**2 / 32 + 45 * e2**3 / 1024) * np.sin(2 * phi)
        + (15 * e2**2 / 256 + 45 * e2**3 / 1024) * np.sin(4 * phi)
        - (35 * e2**3 / 3072) * np.sin(6 * phi)
    )
    easting = 500000.0 + k0 * n * (A + (1 - t + c) * A**3 / 6 + (5 - 18 * t + t**2 + 72 * c - 58 * ep2) * A**5 / 120)
    northing = k0 * (
        m
        + n
        * np.tan(phi)
        * (A**2 / 2 + (5 - t + 9 * c + 4 * c**2) * A**4 / 24 + (61 - 58 * t + t**2 + 600 * c - 330 * ep2) * A**6 / 720)
    )
    return np.where(phi < 0, northing + 10_000_000.0, northing), easting


# --------------------------------------------------------------------------------------------- bag reading


def header_stamp_ns(rawdata: bytes) -> int:
    """A ROS1 message that starts with std_msgs/Header: uint32 seq, uint32 sec, uint32 nsec."""
    _, sec, nsec = struct.unpack_from("<III", rawdata, 0)
    return sec * 1_000_000_000 + nsec


def pointcloud2_xyzi(msg) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> N x 4 float32 (x, y, z, intensity or 0), NaN / zero-range points dropped."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise DatasetError(f"PointCloud2 without field(s) {', '.join(missing)} (has {', '.join(fields)})")
    endian = ">" if msg.is_bigendian else "<"
    names = [n for n in ("x", "y", "z", "intensity") if n in fields]
    dtype = np.dtype(
        {
            "names": names,
            "formats": [endian + POINTFIELD_DTYPES[fields[n].datatype] for n in names],
            "offsets": [fields[n].offset for n in names],
            "itemsize": msg.point_step,
        }
    )
    points = np.frombuffer(bytes(msg.data), dtype=dtype, count=msg.width * msg.height)
    out = np.zeros((len(points), 4), dtype=np.float32)
    for k, n in enumerate(names):
        out[:, k] = points[n]
    keep = np.isfinite(out[:, :3]).all(axis=1) & (np.abs(out[:, :3]).sum(axis=1) > 0)
    return out[keep]


@dataclass
class BagIndex:
    """Pass one over a bag: GPS fixes and the header stamps of every image and scan."""

    gps_t: np.ndarray  # ns
    latlon: np.ndarray  # N x 2
    altitude: np.ndarray
    image_t: np.ndarray
    scan_t: np.ndarray
    lidar_topic: str


def _connections(reader, path: Path, lidar_topic: str | None) -> tuple[list, list, list, str]:
    by_topic = {c.topic: c for c in reader.connections}
    for topic in (GPS_TOPIC, CAMERA_TOPIC):
        if topic not in by_topic:
            raise DatasetError(f"{path}: no {topic!r} topic (found {', '.join(sorted(by_topic))})")
    if lidar_topic is None:
        clouds = sorted(c.topic for c in reader.connections if c.msgtype == POINTCLOUD_TYPE)
        if len(clouds) != 1:
            raise DatasetError(
                f"{path}: expected one {POINTCLOUD_TYPE} topic, found {clouds or 'none'}; pass --lidar-topic"
            )
        lidar_topic = clouds[0]
    elif lidar_topic not in by_topic:
        raise DatasetError(f"{path}: no {lidar_topic!r} topic (found {', '.join(sorted(by_topic))})")
    chosen = [[c for c in reader.connections if c.topic == topic] for topic in (GPS_TOPIC, CAMERA_TOPIC, lidar_topic)]
    return chosen[0], chosen[1], chosen[2], lidar_topic


def index_bag(path: Path, lidar_topic: str | None) -> BagIndex:
    from rosbags.highlevel import AnyReader

    gps_t, latlon, altitude, image_t, scan_t = [], [], [], [], []
    with AnyReader([path]) as reader:
        gps, camera, lidar, lidar_topic = _connections(reader, path, lidar_topic)
        for conn, _, raw in tqdm(
            reader.messages(connections=gps + camera + lidar), desc=f"index {path.stem}", unit="msg", leave=False
        ):
            if conn.topic == GPS_TOPIC:
                fix = reader.deserialize(raw, conn.msgtype)
                if fix.status.status >= 0 and math.isfinite(fix.latitude):  # STATUS_NO_FIX is -1
                    gps_t.append(fix.header.stamp.sec * 1_000_000_000 + fix.header.stamp.nanosec)
                    latlon.append((fix.latitude, fix.longitude))
                    altitude.append(fix.altitude)
            elif conn.topic == CAMERA_TOPIC:
                image_t.append(header_stamp_ns(raw))
            else:
                scan_t.append(header_stamp_ns(raw))
    if len(gps_t) < 2:
        raise DatasetError(f"{path}: fewer than two GPS fixes on {GPS_TOPIC!r}")
    order = np.argsort(gps_t)
    return BagIndex(
        np.asarray(gps_t, np.int64)[order],
        np.asarray(latlon)[order],
        np.asarray(altitude)[order],
        np.sort(np.asarray(image_t, np.int64)),
        np.sort(np.asarray(scan_t, np.int64)),
        lidar_topic,
    )


# --------------------------------------------------------------------------------------------- images


def distorted_at(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where undistorted pixels (camera K) lie in the distorted image: Brown-Conrady radial k1, k2 and
    tangential p1, p2 (OpenCV's model, which process_img.py undistorts with)."""
    k1, k2, p1, p2 = DISTORTION
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]


def process_image(data: bytes, undistort: tuple[int, Remap]) -> Image.Image:
    """CompressedImage bytes -> rotated by 180 degrees, undistorted and resized RGB image."""
    with Image.open(io.BytesIO(bytes(data))) as im:
        rotated = im.convert("RGB").rotate(180)
    if rotated.size != IMAGE_RAW_SIZE:
        raise DatasetError(
            f"camera image of {rotated.size[0]}x{rotated.size[1]}, the camera model is for "
            f"{IMAGE_RAW_SIZE[0]}x{IMAGE_RAW_SIZE[1]}"
        )
    factor, remap = undistort
    return Image.fromarray(remap(np.asarray(rotated.reduce(factor))))


def read_extrinsic(path: Path) -> np.ndarray:
    try:
        matrix = np.loadtxt(require_file(path, "a 4 x 4 LiDAR-to-camera matrix (4 rows of 4 numbers)"), ndmin=2)
    except ValueError as err:
        raise DatasetError(f"{path}: not a matrix of numbers ({err})") from None
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0, 0, 0, 1]])
    if (
        matrix.shape != (4, 4)
        or not np.allclose(matrix[3], [0, 0, 0, 1])
        or abs(np.linalg.det(matrix[:3, :3]) - 1) > 1e-3
    ):
        raise DatasetError(
            f"{path}: expected a rigid 4 x 4 (or 3 x 4) LiDAR-to-camera transform, got shape {matrix.shape}"
        )
    return matrix


def calibration(extrinsic: np.ndarray) -> Calibration:
    width, height = IMAGE_RAW_SIZE
    return Calibration(
        image_width=IMAGE_SIZE[0],
        image_height=IMAGE_SIZE[1],
        fx=float(K[0, 0] / width),
        fy=float(K[1, 1] / height),
        cx=float(K[0, 2] / width),
        cy=float(K[1, 2] / height),
        lidar_to_camera=tuple(tuple(float(v) for v in row) for row in extrinsic),
    )


# --------------------------------------------------------------------------------------------- conversion


def headings(xy: np.ndarray, travelled: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Trajectory heading (from north towards east) over +-HEADING_BASE_M of travel around path lengths `at`."""
    ahead = np.stack([np.interp(at + HEADING_BASE_M, travelled, xy[:, k]) for k in range(2)], axis=1)
    behind = np.stack([np.interp(at - HEADING_BASE_M, travelled, xy[:, k]) for k in range(2)], axis=1)
    d = ahead - behind
    return np.arctan2(d[:, 1], d[:, 0])


def nearest_stamps(stamps: np.ndarray, at: np.ndarray) -> np.ndarray:
    """For each time in `at`, the closest of the sorted `stamps` (int64 ns); a far-away sentinel when empty."""
    if len(stamps) == 0:
        return np.full(len(at), np.iinfo(np.int64).min // 2)
    pos = np.searchsorted(stamps, at)
    lower, upper = stamps[np.clip(pos - 1, 0, len(stamps) - 1)], stamps[np.clip(pos, 0, len(stamps) - 1)]
    return np.where(np.abs(upper - at) < np.abs(lower - at), upper, lower)


def plan_run(
    index: BagIndex, zone: int, run: str, summary: Summary
) -> list[tuple[int, int, float, float, float, float]]:
    """(image stamp, scan stamp, northing, easting, height, yaw) of the samples of one bag."""
    north, east = latlon_to_utm(index.latlon[:, 0], index.latlon[:, 1], zone)
    gps_xy = np.stack([north, east], axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gps_xy, axis=0), axis=1))])
    t = index.image_t
    in_gps = (t >= index.gps_t[0]) & (t <= index.gps_t[-1])
    nearest = nearest_stamps(index.scan_t, t)
    has_scan = np.abs(nearest - t) <= MAX_SCAN_GAP_S * 1e9
    summary.skip(run, "image outside the GPS time range", int((~in_gps).sum()))
    summary.skip(run, f"no Ouster scan within {MAX_SCAN_GAP_S * 1e3:.0f} ms", int((in_gps & ~has_scan).sum()))
    s = np.interp(t, index.gps_t, travelled)
    xy = np.stack([np.interp(s, travelled, gps_xy[:, k]) for k in range(2)], axis=1)
    chosen = sample_by_distance(xy, STEP_M, 0.0, in_gps & has_scan)
    yaw = headings(gps_xy, travelled, s[chosen])
    height = np.interp(t[chosen], index.gps_t, index.altitude)
    return [
        (int(t[i]), int(nearest[i]), float(xy[i, 0]), float(xy[i, 1]), float(h), float(y))
        for i, h, y in zip(chosen, height, yaw)
    ]


def write_run(path: Path, index: BagIndex, plan: list, run: str, condition: str, out: Path) -> list[Sample]:
    """Pass two: decode the chosen images and scans and write the samples."""
    from rosbags.highlevel import AnyReader

    by_image = {p[0]: p for p in plan}
    by_scan: dict[int, list[tuple]] = {}
    for p in plan:
        by_scan.setdefault(p[1], []).append(p)
    undistort = undistort_and_resize(distorted_at, IMAGE_RAW_SIZE, IMAGE_SIZE)
    folder = out / "runs" / run
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "clouds").mkdir(parents=True, exist_ok=True)
    done_images, done_scans = set(), set()
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic in (CAMERA_TOPIC, index.lidar_topic)]
        bar = tqdm(total=2 * len(plan), desc=f"vivid {run}", unit="file", leave=False)
        for conn, _, raw in reader.messages(connections=conns):
            stamp = header_stamp_ns(raw)
            if conn.topic == CAMERA_TOPIC and stamp in by_image and stamp not in done_images:
                process_image(reader.deserialize(raw, conn.msgtype).data, undistort).save(
                    folder / "images" / f"{stamp}.png"
                )
                done_images.add(stamp)
                bar.update()
            elif conn.topic == index.lidar_topic and stamp in by_scan and stamp not in done_scans:
                points = pointcloud2_xyzi(reader.deserialize(raw, conn.msgtype))
                for p in by_scan[stamp]:
                    save_cloud(folder / "clouds" / f"{p[0]}.bin", points)
                    bar.update()
                done_scans.add(stamp)
        bar.close()
    samples = []
    for image_t, _, north, east, height, yaw in plan:
        image, cloud = folder / "images" / f"{image_t}.png", folder / "clouds" / f"{image_t}.bin"
        if image.is_file() and cloud.is_file():
            samples.append(
                Sample(run, image_t // 1000, north, east, height, yaw, image.resolve(), cloud.resolve(), condition)
            )
    return samples


def find_bags(raw: Path) -> dict[str, Path]:
    """run name (e.g. campus_day1) -> bag path, from RAW/driving_full/ or RAW itself."""
    folder = (
        raw / "driving_full" if (raw / "driving_full").is_dir() else require_dir(raw, "the ViViD++ driving_full/*.bag")
    )
    bags = {
        f"{e}_{c}": folder / f"{e}_{c}.bag"
        for e in ENVIRONMENTS
        for c in CONDITIONS
        if (folder / f"{e}_{c}.bag").is_file()
    }
    if not bags:
        raise DatasetError(
            f"{folder}: no driving bags named like campus_day1.bag "
            f"(environments {ENVIRONMENTS}, conditions {CONDITIONS})"
        )
    return bags


def convert_vivid(
    raw: Path, out: Path, extrinsic_path: Path, lidar_topic: str | None = None
) -> tuple[PlaceDataset, PlaceDataset]:
    """Convert the driving bags into OUT/eval (day1, day2, night) and OUT/train (day1, hard links)."""
    raw, out = Path(raw), Path(out)
    bags = find_bags(raw)
    calib = calibration(read_extrinsic(Path(extrinsic_path)))
    environments = sorted({r.split("_", 1)[0] for r in bags})
    missing = [f"{e}_{c}.bag" for e in environments for c in ("day1", "day2") if f"{e}_{c}" not in bags]
    if missing:
        raise DatasetError(f"{raw}: the protocol needs {', '.join(missing)} (day1 trains, day2 is the database)")
    runs = [r for r in bags if r.split("_", 1)[1] in EVAL_CONDITIONS]
    summary = Summary("vivid++")
    indexes = {run: index_bag(bags[run], lidar_topic) for run in runs}
    zone = utm_zone(float(indexes[runs[0]].latlon[0, 1]))
    eval_root = out / "eval"
    samples: list[Sample] = []
    for run in runs:
        plan = plan_run(indexes[run], zone, run, summary)
        run_samples = write_run(bags[run], indexes[run], plan, run, run.split("_", 1)[1], eval_root)
        summary.skip(run, "image or scan message missing in pass two", len(plan) - len(run_samples))
        samples.extend(run_samples)
    eval_runs = [r for r in runs if any(s.run == r for s in samples)]
    regions = []
    for env in environments:
        xy = np.array([[s.northing, s.easting] for s in samples if s.run.startswith(env + "_")]).reshape(-1, 2)
        if len(xy):
            regions.append(enclosing_region(env, xy, REGION_MARGIN_M))
    evaluation = finish(
        eval_root, _header(calib, eval_runs, tuple(regions), "eval"), samples, replace(summary, dataset="vivid++ eval")
    )
    train_runs = [r for r in eval_runs if r.split("_", 1)[1] in TRAIN_CONDITIONS]
    train_samples = [_linked(s, eval_root, out / "train") for s in samples if s.run in train_runs]
    training = finish(
        out / "train", _header(calib, train_runs, (), "train"), train_samples, replace(summary, dataset="vivid++ train")
    )
    return training, evaluation


def _header(calib: Calibration, runs: list[str], regions: tuple[Region, ...], what: str) -> Header:
    return Header(
        name=f"vivid++-{what}",
        calibration=calib,
        train=TRAIN,
        eval=EVAL,
        test_regions=regions,
        runs=tuple(runs),
        cloud_frame="Ouster frame as published: x forward, y left, z up, metres (single scan)",
        description="ViViD++ driving, RGB 640x360 undistorted + Ouster scan every 5 m (UTM).",
        eval_pairs=tuple(
            (f"{env}_{q}", f"{env}_{d}")
            for env in sorted({r.split("_", 1)[0] for r in runs})
            for q, d in EVAL_PAIRS
            if f"{env}_{q}" in runs and f"{env}_{d}" in runs
        ),
    )


def _linked(sample: Sample, source_root: Path, target_root: Path) -> Sample:
    """The sample with its files hard-linked (copied across file systems) from one dataset folder to another."""
    files = {}
    for key in ("image", "cloud"):
        source = getattr(sample, key)
        target = target_root / source.relative_to(source_root.resolve())
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            target.unlink()
        try:
            os.link(source, target)
        except OSError:
            shutil.copyfile(source, target)
        files[key] = target.resolve()
    return replace(sample, **files)
