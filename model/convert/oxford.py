"""Oxford RobotCar -> place dataset, with the PointNetVLAD / Cattaneo et al. protocol the paper follows.

The download (one folder per run, as the dataset's tar chunks extract) and the SDK (robotcar-dataset-sdk):

    RAW/<yyyy-mm-dd-hh-mm-ss>/stereo.timestamps         "<unix us> <chunk>" per image
    RAW/<run>/stereo/centre/<unix us>.png               raw Bayer (GBRG) 8-bit images of the narrow stereo left
    RAW/<run>/lms_front.timestamps                      "<unix us> <chunk>" per scan
    RAW/<run>/lms_front/<unix us>.bin                   float64 (x, y, reflectance) per beam, in the scan plane
    RAW/<run>/gps/ins.csv                               timestamp,ins_status,latitude,longitude,altitude,northing,
                                                        easting,down,utm_zone,velocity_north,velocity_east,
                                                        velocity_down,roll,pitch,yaw
    SDK/extrinsics/{stereo,lms_front,ins}.txt           "x y z roll pitch yaw" of the sensor in the vehicle frame
    SDK/models/stereo_narrow_left.txt                   "fx fy cx cy" then the 4 x 4 G_camera_image rows
    SDK/models/stereo_narrow_left_distortion_lut.bin    float64: all distorted u, then all distorted v, for every
                                                        undistorted pixel in row-major order

Frames (the SDK's): a pose is Rz(yaw) Ry(pitch) Rx(roll) with translation; the INS gives the vehicle in UTM
(northing, easting, down; body x forward, y right, z down); G_ins_laser = G_vehicle_ins^-1 G_vehicle_laser;
points go to the camera by G_camera_vehicle G_vehicle_ins and to the pinhole (z forward) frame by
G_camera_image^-1. Our cloud frame is the INS body at the image time turned to x forward, y left, z up.

Samples every 5 m of INS trajectory, at the centre image's timestamp: the image demosaiced, undistorted with the
LUT and resized to 320 x 240 (normalised intrinsics are unchanged by the resize); the submap accumulated from
the lms_front scans of the next 50 m of travel, cropped to x (0, 50), |y| < 25, |z| < 25 and its ground plane
removed by RANSAC. Test regions: four +-150 m boxes; positives within 20 m and |yaw difference| < 0.5 rad. The
evaluation uses the runs converted (convert the 23 test runs, or pass them with --runs).
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.ndimage import convolve, map_coordinates
from scipy.spatial.transform import Rotation, Slerp
from tqdm import tqdm

from model.convert.common import (
    Remap,
    Summary,
    finish,
    require_dir,
    require_file,
    sample_by_distance,
    se3_from_xyzrpy,
    undistort_and_resize,
)
from model.data.format import Calibration, Header, PlaceDataset, Region, Sample, Thresholds, save_cloud
from model.errors import DatasetError

RUN_NAME = re.compile(r"^\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2}$")
INS_COLUMNS = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")
CAMERA_MODEL = "stereo_narrow_left"  # the SDK's model for stereo/centre
# Test-region centres (northing, easting), boxes of +-150 m (docs/reference.md#oxford-robotcar).
REGION_CENTRES = {
    "P1": (5735712.768124, 620084.402381),
    "P2": (5735611.299219, 620540.270327),
    "P3": (5735237.358209, 620543.094379),
    "P4": (5734749.303802, 619932.693364),
}
REGION_HALF_SIZE_M = 150.0
STEP_M = 5.0
SUBMAP_LENGTH_M = 50.0
CROP_X = (0.0, 50.0)
CROP_YZ = 25.0
GROUND_DISTANCE_M = 0.25  # RANSAC inlier distance to the ground plane
IMAGE_SIZE = (320, 240)
TRAIN = Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5)
EVAL = Thresholds(positive_m=20.0, yaw_rad=0.5)
# INS body (x forward, y right, z down) <-> cloud frame (x forward, y left, z up); its own inverse.
BODY_TO_CLOUD = np.diag([1.0, -1.0, -1.0, 1.0])


def test_regions() -> tuple[Region, ...]:
    h = REGION_HALF_SIZE_M
    return tuple(Region(name, n - h, n + h, e - h, e + h) for name, (n, e) in REGION_CENTRES.items())


# --------------------------------------------------------------------------------------------- SDK files


def read_extrinsic(path: Path) -> np.ndarray:
    """extrinsics/<sensor>.txt: one line "x y z roll pitch yaw" -> 4 x 4 pose in the vehicle frame."""
    text = require_file(path, 'one line "x y z roll pitch yaw" (robotcar-dataset-sdk/extrinsics)').read_text().split()
    try:
        values = [float(v) for v in text]
    except ValueError:
        raise DatasetError(
            f"{path}: expected six numbers 'x y z roll pitch yaw', got {' '.join(text)[:60]!r}"
        ) from None
    if len(values) != 6:
        raise DatasetError(f"{path}: expected six numbers 'x y z roll pitch yaw', got {len(values)}")
    return se3_from_xyzrpy(*values)


@dataclass(frozen=True)
class CameraModel:
    """An SDK camera model: pinhole intrinsics (pixels), G_camera_image and the undistortion LUT (N x 2: the
    distorted (u, v) of every undistorted pixel, row-major)."""

    fx: float
    fy: float
    cx: float
    cy: float
    G_camera_image: np.ndarray
    lut: np.ndarray

    def undistortion(self, width: int, height: int) -> tuple[int, Remap]:
        """(box-reduction factor, map) that undistort width x height images straight to IMAGE_SIZE; the LUT is
        interpolated bilinearly between its integer pixels."""
        if height * width != len(self.lut):
            raise DatasetError(
                f"images of {width}x{height} pixels do not match the camera model's LUT ({len(self.lut)} entries)"
            )
        lut_u, lut_v = self.lut[:, 0].reshape(height, width), self.lut[:, 1].reshape(height, width)

        def distorted_at(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            at = [np.clip(v, 0, height - 1), np.clip(u, 0, width - 1)]
            return map_coordinates(lut_u, at, order=1), map_coordinates(lut_v, at, order=1)

        return undistort_and_resize(distorted_at, (width, height), IMAGE_SIZE)


def read_camera_model(models: Path, name: str = CAMERA_MODEL) -> CameraModel:
    path = require_file(models / f"{name}.txt", '"fx fy cx cy" then four rows of G_camera_image')
    try:
        rows = [[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()]
    except ValueError:
        raise DatasetError(f"{path}: not numbers") from None
    if len(rows) != 5 or len(rows[0]) != 4 or any(len(r) != 4 for r in rows[1:]):
        raise DatasetError(f"{path}: expected a line 'fx fy cx cy' and four rows of 4 numbers (G_camera_image)")
    lut_path = require_file(models / f"{name}_distortion_lut.bin", "float64 undistortion look-up table")
    lut = np.fromfile(lut_path, dtype=np.float64)
    if lut.size == 0 or lut.size % 2:
        raise DatasetError(f"{lut_path}: {lut.size} float64 values, expected 2 per pixel")
    fx, fy, cx, cy = rows[0]
    return CameraModel(fx, fy, cx, cy, np.array(rows[1:]), lut.reshape(2, -1).T)


def demosaic_gbrg(raw: np.ndarray) -> np.ndarray:
    """Bilinear demosaicing of a GBRG Bayer mosaic (row 0: G B G B..., row 1: R G R G...) -> H x W x 3 uint8."""
    raw = raw.astype(np.float64)
    rows, cols = np.indices(raw.shape)
    red = (rows % 2 == 1) & (cols % 2 == 0)
    blue = (rows % 2 == 0) & (cols % 2 == 1)
    green = ~(red | blue)
    k_rb = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]]) / 4.0
    k_g = np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]]) / 4.0
    planes = [convolve(raw * mask, k, mode="mirror") for mask, k in ((red, k_rb), (green, k_g), (blue, k_rb))]
    return np.clip(np.stack(planes, axis=-1), 0, 255).round().astype(np.uint8)


# --------------------------------------------------------------------------------------------- run files


def read_timestamps(path: Path) -> np.ndarray:
    """<sensor>.timestamps: "<unix microseconds> <chunk>" per line -> int64 microseconds."""
    values = []
    for number, line in enumerate(
        require_file(path, '"<unix microseconds> <chunk>" lines').read_text().splitlines(), 1
    ):
        if line.strip():
            try:
                values.append(int(line.split()[0]))
            except ValueError:
                raise DatasetError(
                    f"{path}:{number}: expected '<unix microseconds> <chunk>', got {line[:60]!r}"
                ) from None
    if not values:
        raise DatasetError(f"{path}: no timestamps")
    return np.array(values, dtype=np.int64)


@dataclass
class InsTrajectory:
    """gps/ins.csv: UTM position (northing, easting, down) and attitude, interpolated linearly / by slerp."""

    timestamps: np.ndarray  # int64 microseconds, increasing
    positions: np.ndarray  # N x 3
    rotations: Rotation

    def covers(self, t: np.ndarray) -> np.ndarray:
        return (t >= self.timestamps[0]) & (t <= self.timestamps[-1])

    def position(self, t: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, self.timestamps, self.positions[:, k]) for k in range(3)], axis=1)

    def poses(self, t: np.ndarray) -> np.ndarray:
        """K x 4 x 4 world-from-body poses at times inside the trajectory."""
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = Slerp(self.timestamps, self.rotations)(t).as_matrix()
        T[:, :3, 3] = self.position(t)
        return T

    def travelled(self, t: np.ndarray) -> np.ndarray:
        """Path length in the ground plane (metres from the first INS row) at times t."""
        steps = np.linalg.norm(np.diff(self.positions[:, :2], axis=0), axis=1)
        return np.interp(t, self.timestamps, np.concatenate([[0.0], np.cumsum(steps)]))

    def time_at(self, travelled_m: np.ndarray) -> np.ndarray:
        steps = np.linalg.norm(np.diff(self.positions[:, :2], axis=0), axis=1)
        path = np.concatenate([[0.0], np.cumsum(steps)])
        return np.interp(travelled_m, path, self.timestamps, right=np.inf)


def read_ins(path: Path) -> InsTrajectory:
    require_file(path, "the INS log gps/ins.csv (" + ",".join(INS_COLUMNS) + ", ...)")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [c.strip() for c in next(reader, [])]
        missing = [c for c in INS_COLUMNS if c not in header]
        if missing:
            raise DatasetError(
                f"{path}:1: missing column(s) {', '.join(missing)} (found {', '.join(header) or 'nothing'})"
            )
        col = [header.index(c) for c in INS_COLUMNS]
        rows = []
        for row in reader:
            if not row:
                continue
            try:
                rows.append([float(row[i]) for i in col])
            except (ValueError, IndexError):
                raise DatasetError(f"{path}:{reader.line_num}: expected numbers in {', '.join(INS_COLUMNS)}") from None
    if len(rows) < 2:
        raise DatasetError(f"{path}: needs at least two INS rows, found {len(rows)}")
    data = np.array(rows)
    t = data[:, 0].astype(np.int64)
    if np.any(np.diff(t) <= 0):
        raise DatasetError(f"{path}: timestamps must increase")
    rotations = Rotation.from_euler("ZYX", data[:, [6, 5, 4]])  # Rz(yaw) Ry(pitch) Rx(roll)
    return InsTrajectory(t, data[:, 1:4], rotations)


@lru_cache(maxsize=4096)
def read_lms_scan(path: Path) -> np.ndarray:
    """lms_front/<t>.bin: float64 (x, y, reflectance) triples in the scan plane -> N x 4 (x, y, 0, reflectance)."""
    raw = np.fromfile(path, dtype=np.float64)
    if raw.size % 3:
        raise DatasetError(f"{path}: {raw.size} float64 values, not (x, y, reflectance) triples")
    xyr = raw.reshape(-1, 3)
    return np.stack([xyr[:, 0], xyr[:, 1], np.zeros(len(xyr)), xyr[:, 2]], axis=1)


# --------------------------------------------------------------------------------------------- submaps


def remove_ground(points: np.ndarray) -> np.ndarray:
    """Drop the inliers of the dominant plane found by RANSAC when that plane is level (|normal z| > 0.9),
    so a submap without visible ground never loses a wall instead."""
    import open3d as o3d

    if len(points) < 50:
        return points
    o3d.utility.random.seed(0)  # reproducible conversions
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    plane, inliers = cloud.segment_plane(distance_threshold=GROUND_DISTANCE_M, ransac_n=3, num_iterations=1000)
    if abs(plane[2]) / np.linalg.norm(plane[:3]) < 0.9:
        return points
    keep = np.ones(len(points), dtype=bool)
    keep[inliers] = False
    return points[keep]


def crop(points: np.ndarray) -> np.ndarray:
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return points[(x > CROP_X[0]) & (x < CROP_X[1]) & (np.abs(y) < CROP_YZ) & (np.abs(z) < CROP_YZ)]


def build_submap(
    ins: InsTrajectory, scan_times: np.ndarray, scan_dir: Path, ins_to_laser: np.ndarray, t: int
) -> np.ndarray:
    """The lms_front scans taken while the vehicle drives the SUBMAP_LENGTH_M after time t, each placed by
    its own INS pose, expressed in the cloud frame at t; cropped, ground removed."""
    t_end = ins.time_at(ins.travelled(np.array([t]))[0] + SUBMAP_LENGTH_M)
    chosen = scan_times[(scan_times >= t) & (scan_times <= t_end)]
    world_from_body = ins.poses(np.concatenate([[t], chosen]).astype(np.float64))
    cloud_from_world = BODY_TO_CLOUD @ np.linalg.inv(world_from_body[0])
    parts = []
    for pose, stamp in zip(world_from_body[1:], chosen):
        path = scan_dir / f"{stamp}.bin"
        if not path.is_file():
            continue
        scan = read_lms_scan(path)
        T = cloud_from_world @ pose @ ins_to_laser
        parts.append(np.concatenate([scan[:, :3] @ T[:3, :3].T + T[:3, 3], scan[:, 3:]], axis=1))
    if not parts:
        return np.zeros((0, 4))
    return remove_ground(crop(np.concatenate(parts)))


# --------------------------------------------------------------------------------------------- conversion


@dataclass
class Rig:
    camera: CameraModel
    ins_to_laser: np.ndarray  # G_ins_laser
    calibration: Calibration
    undistort: tuple[int, Remap]  # box-reduction factor, then the undistorting resampling


def read_rig(sdk: Path, image_size: tuple[int, int]) -> Rig:
    extrinsics = require_dir(sdk / "extrinsics", "the SDK's extrinsics/*.txt (pass --sdk robotcar-dataset-sdk)")
    models = require_dir(sdk / "models", "the SDK's camera models/*.txt and *_distortion_lut.bin (pass --sdk)")
    vehicle_ins = read_extrinsic(extrinsics / "ins.txt")
    vehicle_laser = read_extrinsic(extrinsics / "lms_front.txt")
    camera_vehicle = read_extrinsic(extrinsics / "stereo.txt")
    camera = read_camera_model(models)
    # cloud frame -> INS body -> camera (SDK G_camera_vehicle G_vehicle_ins) -> pinhole image frame.
    lidar_to_camera = np.linalg.inv(camera.G_camera_image) @ camera_vehicle @ vehicle_ins @ BODY_TO_CLOUD
    width, height = image_size
    calibration = Calibration(
        image_width=IMAGE_SIZE[0],
        image_height=IMAGE_SIZE[1],
        fx=camera.fx / width,
        fy=camera.fy / height,
        cx=camera.cx / width,
        cy=camera.cy / height,
        lidar_to_camera=tuple(tuple(float(v) for v in row) for row in lidar_to_camera),
    )
    return Rig(camera, np.linalg.inv(vehicle_ins) @ vehicle_laser, calibration, camera.undistortion(width, height))


def _image_size(folder: Path, timestamps: np.ndarray) -> tuple[int, int]:
    for t in timestamps:
        path = folder / f"{t}.png"
        if path.is_file():
            with Image.open(path) as im:
                return im.size
    raise DatasetError(f"{folder}: none of the images listed in stereo.timestamps exists")


def load_centre_image(path: Path, undistort: tuple[int, Remap]) -> Image.Image:
    """Raw Bayer PNG -> demosaiced, undistorted, resized RGB image."""
    with Image.open(path) as im:
        raw = np.asarray(im)
    if raw.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel Bayer (GBRG) image, got shape {raw.shape}")
    factor, remap = undistort
    reduced = Image.fromarray(demosaic_gbrg(raw)).reduce(factor)
    return Image.fromarray(remap(np.asarray(reduced)))


def convert_run(
    raw: Path, run: str, out: Path, rig: Rig | None, sdk: Path, summary: Summary
) -> tuple[list[Sample], Rig]:
    folder = raw / run
    image_dir = require_dir(folder / "stereo" / "centre", "the centre stereo images <timestamp>.png")
    scan_dir = require_dir(folder / "lms_front", "the front 2D LiDAR scans <timestamp>.bin")
    image_times = read_timestamps(folder / "stereo.timestamps")
    scan_times = read_timestamps(folder / "lms_front.timestamps")
    ins = read_ins(folder / "gps" / "ins.csv")
    rig = rig or read_rig(sdk, _image_size(image_dir, image_times))

    has_image = np.array([(image_dir / f"{t}.png").is_file() for t in image_times])
    in_ins = ins.covers(image_times)
    lidar_end = min(int(scan_times[-1]), int(ins.timestamps[-1]))
    ahead = np.zeros(len(image_times), dtype=bool)
    ahead[in_ins] = ins.time_at(ins.travelled(image_times[in_ins]) + SUBMAP_LENGTH_M) <= lidar_end
    summary.skip(run, "stereo/centre image missing", int((~has_image).sum()))
    summary.skip(run, "outside the INS time range", int((has_image & ~in_ins).sum()))
    summary.skip(
        run, f"less than {SUBMAP_LENGTH_M:.0f} m of LiDAR ahead (end of run)", int((has_image & in_ins & ~ahead).sum())
    )
    usable = np.flatnonzero(in_ins)
    xy = ins.position(image_times[usable])[:, :2]
    chosen = usable[sample_by_distance(xy, STEP_M, 0.0, (has_image & ahead)[usable])]

    samples = []
    world_from_body = ins.poses(image_times[chosen].astype(np.float64)) if len(chosen) else np.zeros((0, 4, 4))
    for i, pose in tqdm(
        zip(chosen, world_from_body), total=len(chosen), desc=f"oxford {run}", unit="sample", leave=False
    ):
        t = int(image_times[i])
        cloud = build_submap(ins, scan_times, scan_dir, rig.ins_to_laser, t)
        if len(cloud) == 0:
            summary.skip(run, "empty submap after crop and ground removal")
            continue
        image_path = out / "runs" / run / "images" / f"{t}.png"
        cloud_path = out / "runs" / run / "clouds" / f"{t}.bin"
        image_path.parent.mkdir(parents=True, exist_ok=True)
        load_centre_image(image_dir / f"{t}.png", rig.undistort).save(image_path)
        save_cloud(cloud_path, cloud)
        yaw = Rotation.from_matrix(pose[:3, :3]).as_euler("ZYX")[0]  # heading from north towards east
        samples.append(
            Sample(
                run,
                t,
                float(pose[0, 3]),
                float(pose[1, 3]),
                float(-pose[2, 3]),
                float(yaw),
                image_path.resolve(),
                cloud_path.resolve(),
            )
        )
    return samples, rig


def find_runs(raw: Path) -> tuple[str, ...]:
    runs = tuple(
        sorted(
            p.name
            for p in require_dir(raw, "Oxford RobotCar run folders").iterdir()
            if p.is_dir() and RUN_NAME.match(p.name)
        )
    )
    if not runs:
        raise DatasetError(
            f"{raw}: no run folders named like 2014-05-19-13-20-57 (each with stereo/, lms_front/, gps/)"
        )
    return runs


def convert_oxford(raw: Path, out: Path, sdk: Path | None = None, runs: tuple[str, ...] | None = None) -> PlaceDataset:
    """Convert the given runs (default: every run folder in `raw`); `sdk` holds extrinsics/ and models/."""
    raw, out = Path(raw), Path(out)
    sdk = raw if sdk is None else Path(sdk)
    runs = runs or find_runs(raw)
    for run in runs:
        require_dir(raw / run, "a run folder with stereo/centre/, lms_front/, gps/ins.csv and the .timestamps files")
    summary = Summary("oxford-robotcar")
    samples: list[Sample] = []
    written: list[str] = []
    rig = None
    for run in runs:
        run_samples, rig = convert_run(raw, run, out, rig, sdk, summary)
        if run_samples:
            samples.extend(run_samples)
            written.append(run)
    header = Header(
        name="oxford-robotcar",
        calibration=rig.calibration,
        train=TRAIN,
        eval=EVAL,
        test_regions=test_regions(),
        runs=tuple(written),
        cloud_frame="INS body at the image time: x forward, y left, z up, metres (lms_front submap)",
        description="Oxford RobotCar: stereo centre 320x240 undistorted, lms_front submaps of 50 m, every 5 m (UTM).",
    )
    return finish(out, header, samples, summary)
