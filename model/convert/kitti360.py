"""KITTI-360 -> place datasets with LIP-Loc's protocol: train on drives 0003-0007, 0009, 0010, test on 0000.

The download, in the layout of the KITTI-360 documentation that LIP-Loc reads (<drive> =
2013_05_28_drive_NNNN_sync, frames FFFFFFFFFF with 10 digits):

    RAW/data_2d_raw/<drive>/image_00/data_rect/F.png      left perspective camera, rectified (1408 x 376)
    RAW/data_2d_raw/<drive>/image_00/timestamps.txt       optional: "YYYY-MM-DD hh:mm:ss.fffffffff" per frame
    RAW/data_3d_raw/<drive>/velodyne_points/data/F.bin    float32 x, y, z, reflectance (Velodyne: x forward,
                                                          y left, z up)
    RAW/data_poses/<drive>/poses.txt                      "frame r11 r12 r13 t1 ... r33 t3": the 3 x 4 pose of the
                                                          GPS/IMU in the world frame, for the frames that have one
    RAW/calibration/perspective.txt                       "KEY: values" lines, among them P_rect_00 (3 x 4) and
                                                          R_rect_00 (3 x 3); others (calib_time, S_00, ...) unread
    RAW/calibration/calib_cam_to_velo.txt                 12 numbers: camera 0 (unrectified) -> Velodyne, 3 x 4

Camera: the devkit projects a Velodyne point p by P_rect_00 R_rect_00 inv(T_velo<-cam0) p, and P_rect_00 =
K [I | 0], so lidar_to_camera = R_rect_00 inv(T_velo<-cam0) (KITTI's T_cam<-cam0 from P's last column, here the
identity, included) and K = P_rect_00[:, :3] normalised by the image size. The clouds are the Velodyne scans as
published; one calibration serves every drive.

Poses: poses.txt, not cam0_to_world.txt. poses.txt holds the vehicle (GPS/IMU, x forward) pose, the one the
other converters use (Oxford's INS); cam0_to_world.txt is the rectified camera 0 in the same frame (poses.txt
composed with calib_cam_to_pose.txt and R_rect_00^-1) for the same frames. The world frame is the devkit's
(convertOxtsToPose): metres of a Mercator projection from one origin in Karlsruhe, x east, y north, z up, shared
by all drives; northing = y, easting = x, height = z, yaw = heading of the IMU x axis from northing towards
easting. Only frames listed in poses.txt are used (the first frames of a drive have none); those and frames
missing their image or scan are counted in the summary. timestamp_us comes from image_00/timestamps.txt (read
as UTC), or is frame x 100 ms (10 Hz) without it.

Protocol (LIP-Loc: train on 0003-0007, 0009, 0010, evaluate 0000 with a 20 m threshold): two datasets, like
the ViViD++ converter. OUT/train holds the training drives (--train-drives), a sample every 5 m (--step-m), no
test regions. OUT/eval holds each test drive (--test-drives) twice: run "NNNN" (the database, from 0 m) and
"NNNN_query" (from 2.5 m, --query-offset-m), both every --step-m, one test region around the query run and the
evaluation pair (NNNN_query, NNNN). Positives within 20 m (--positive-m) without a yaw limit; training
positives within 10 m (|yaw difference| < 0.5 rad), negatives beyond 25 m.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from model.convert.common import Summary, enclosing_region, finish, pinhole_calibration, require_dir, sample_by_distance
from model.convert.kitti import camera2_from_cam0, homogeneous, parse_calib, read_rows
from model.data.format import Calibration, Header, PlaceDataset, Sample, Thresholds
from model.errors import DatasetError

TRAIN_DRIVES = ("0003", "0004", "0005", "0006", "0007", "0009", "0010")
TEST_DRIVES = ("0000",)
STEP_M = 5.0
QUERY_OFFSET_M = 2.5
POSITIVE_M = 20.0
REGION_MARGIN_M = 50.0
FRAME_PERIOD_US = 100_000
QUERY_SUFFIX = "_query"
TRAIN = Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5)
DRIVE_NAME = re.compile(r"^(?:2013_05_28_drive_)?(\d{1,4})(?:_sync)?$")


def drive_folder(drive: str) -> str:
    return f"2013_05_28_drive_{drive}_sync"


def drive_id(text: str) -> str:
    """'0', '0003' or '2013_05_28_drive_0003_sync' -> '0003'."""
    match = DRIVE_NAME.match(str(text))
    if match is None:
        raise DatasetError(f"drive {text!r}: expected a number such as 0003 or a name like 2013_05_28_drive_0003_sync")
    return f"{int(match.group(1)):04d}"


# --------------------------------------------------------------------------------------------- calibration


def read_calibration(raw: Path, width: int, height: int) -> Calibration:
    folder = require_dir(raw / "calibration", "perspective.txt and calib_cam_to_velo.txt")
    perspective = parse_calib(folder / "perspective.txt", {"P_rect_00": 12, "R_rect_00": 9},
                              "KITTI-360 calibration ('KEY: values' lines)")
    P = perspective["P_rect_00"].reshape(3, 4)
    R_rect = homogeneous(perspective["R_rect_00"].reshape(3, 3))
    velo_path = folder / "calib_cam_to_velo.txt"
    velo_from_cam0 = read_rows(velo_path, 12, "12 numbers: camera 0 -> Velodyne (3 x 4)")
    if len(velo_from_cam0) != 1:
        raise DatasetError(f"{velo_path}: expected one line of 12 numbers, got {len(velo_from_cam0)} lines")
    lidar_to_camera = camera2_from_cam0(P) @ R_rect @ np.linalg.inv(homogeneous(velo_from_cam0.reshape(3, 4)))
    return pinhole_calibration(P[:, :3], width, height, lidar_to_camera)


# --------------------------------------------------------------------------------------------- drives


def read_timestamps(path: Path) -> np.ndarray:
    """timestamps.txt: "YYYY-MM-DD hh:mm:ss.fffffffff" per frame -> int64 microseconds (as UTC)."""
    stamps = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        whole, _, fraction = line.strip().partition(".")
        try:
            seconds = datetime.strptime(whole, "%Y-%m-%d %H:%M:%S").replace(tzinfo=UTC).timestamp()
            micro = round(int((fraction or "0").ljust(9, "0")[:9]) / 1000)
        except ValueError:
            raise DatasetError(
                f"{path}:{number}: expected 'YYYY-MM-DD hh:mm:ss.fffffffff', got {line[:60]!r}"
            ) from None
        stamps.append(int(seconds) * 1_000_000 + micro)
    return np.array(stamps, dtype=np.int64)


@dataclass
class Drive:
    """One drive's posed frames (sorted) and where their files are."""

    name: str
    images: Path
    scans: Path
    frames: np.ndarray  # int64
    timestamps_us: np.ndarray
    xy: np.ndarray  # northing, easting
    height: np.ndarray
    yaw: np.ndarray

    def image(self, frame: int) -> Path:
        return self.images / f"{frame:010d}.png"

    def scan(self, frame: int) -> Path:
        return self.scans / f"{frame:010d}.bin"


def read_drive(raw: Path, drive: str) -> Drive:
    folder = drive_folder(drive)
    images = require_dir(raw / "data_2d_raw" / folder / "image_00" / "data_rect", "the rectified images F.png")
    scans = require_dir(raw / "data_3d_raw" / folder / "velodyne_points" / "data", "the Velodyne scans F.bin")
    poses_path = raw / "data_poses" / folder / "poses.txt"
    rows = read_rows(poses_path, 13, "per posed frame: the frame index and a 3 x 4 GPS/IMU -> world pose")
    frames = rows[:, 0].astype(np.int64)
    if np.any(frames != rows[:, 0]) or np.any(frames < 0):
        raise DatasetError(f"{poses_path}: the first number of a line must be a frame index (0, 1, ...)")
    if np.any(np.diff(frames) <= 0):
        raise DatasetError(f"{poses_path}: frame indices must increase line by line")
    T = rows[:, 1:].reshape(-1, 3, 4)
    stamps_path = images.parent / "timestamps.txt"
    if stamps_path.is_file():
        stamps = read_timestamps(stamps_path)
        if frames[-1] >= len(stamps):
            raise DatasetError(f"{stamps_path}: {len(stamps)} lines, but {poses_path} has frame {frames[-1]}")
        timestamps = stamps[frames]
    else:
        timestamps = frames * FRAME_PERIOD_US
    xy = np.stack([T[:, 1, 3], T[:, 0, 3]], axis=1)
    yaw = np.arctan2(T[:, 0, 0], T[:, 1, 0])  # the IMU x axis: east and north components
    return Drive(drive, images, scans, frames, timestamps, xy, T[:, 2, 3], yaw)


def plan(drive: Drive, run: str, step_m: float, offset_m: float, summary: Summary) -> np.ndarray:
    """Indices (into drive.frames) of the run's samples; frames without pose or files are counted once."""
    has_image = np.array([drive.image(int(f)).is_file() for f in drive.frames], dtype=bool)
    has_scan = np.array([drive.scan(int(f)).is_file() for f in drive.frames], dtype=bool)
    if not run.endswith(QUERY_SUFFIX):
        posed = set(drive.frames.tolist())
        unposed = sum(1 for p in drive.images.glob("*.png") if p.stem.isdigit() and int(p.stem) not in posed)
        summary.skip(run, "no pose in poses.txt", unposed)
        summary.skip(run, "image_00/data_rect PNG missing", int((~has_image).sum()))
        summary.skip(run, "velodyne_points/data bin missing", int((has_image & ~has_scan).sum()))
    return sample_by_distance(drive.xy, step_m, offset_m, has_image & has_scan)


def write_run(drive: Drive, run: str, chosen: np.ndarray, out: Path) -> list[Sample]:
    samples = []
    for i in tqdm(chosen, desc=f"kitti360 {run}", unit="frame", leave=False):
        frame = int(drive.frames[i])
        image = out / "runs" / run / "images" / f"{frame:010d}.png"
        cloud = out / "runs" / run / "clouds" / f"{frame:010d}.bin"
        for source, target in ((drive.image(frame), image), (drive.scan(frame), cloud)):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
        samples.append(
            Sample(
                run=run,
                timestamp_us=int(drive.timestamps_us[i]),
                northing=float(drive.xy[i, 0]),
                easting=float(drive.xy[i, 1]),
                height=float(drive.height[i]),
                yaw=float(drive.yaw[i]),
                image=image.resolve(),
                cloud=cloud.resolve(),
            )
        )
    return samples


def _image_size(drives: list[Drive]) -> tuple[int, int]:
    for drive in drives:
        for frame in drive.frames:
            if drive.image(int(frame)).is_file():
                with Image.open(drive.image(int(frame))) as im:
                    return im.size
    raise DatasetError(f"{drives[0].images}: none of the posed frames has an image")


def convert_kitti360(
    raw: Path,
    out: Path,
    train_drives: tuple[str, ...] = TRAIN_DRIVES,
    test_drives: tuple[str, ...] = TEST_DRIVES,
    step_m: float = STEP_M,
    query_offset_m: float = QUERY_OFFSET_M,
    positive_m: float = POSITIVE_M,
) -> dict[str, PlaceDataset]:
    """Convert into OUT/train (the training drives) and OUT/eval (each test drive as database and query run);
    either may be left out by passing no drives for it. Returns {"train": ..., "eval": ...} as written."""
    raw, out = Path(raw), Path(out)
    train_drives = tuple(dict.fromkeys(drive_id(d) for d in train_drives))
    test_drives = tuple(dict.fromkeys(drive_id(d) for d in test_drives))
    both = sorted(set(train_drives) & set(test_drives))
    if both:
        raise DatasetError(f"drive(s) {', '.join(both)} given for both training and testing")
    if not train_drives and not test_drives:
        raise DatasetError("no drives to convert")
    drives = {d: read_drive(raw, d) for d in train_drives + test_drives}
    calibration = read_calibration(raw, *_image_size(list(drives.values())))
    evaluation = Thresholds(positive_m=positive_m)
    datasets = {}
    for what, names in (("train", train_drives), ("eval", test_drives)):
        if not names:
            continue
        summary = Summary(f"kitti-360 {what}")
        plans = [(d, d, 0.0) for d in names]
        if what == "eval":  # each test drive once more, as the query run
            plans += [(d, d + QUERY_SUFFIX, query_offset_m) for d in names]
        samples, runs = [], []
        for drive, run, offset in plans:
            chosen = plan(drives[drive], run, step_m, offset, summary)
            if len(chosen):  # a run without a usable frame is left out (its frames are in the summary)
                samples.extend(write_run(drives[drive], run, chosen, out / what))
                runs.append(run)
        pairs = [(d + QUERY_SUFFIX, d) for d in names if d in runs and d + QUERY_SUFFIX in runs]
        header = Header(
            name=f"kitti-360-{what}",
            calibration=calibration,
            train=TRAIN,
            eval=evaluation,
            test_regions=tuple(
                enclosing_region(d, [(s.northing, s.easting) for s in samples if s.run == q], REGION_MARGIN_M)
                for q, d in pairs
            ),
            runs=tuple(runs),
            cloud_frame="Velodyne HDL-64E as published: x forward, y left, z up, metres (single scan)",
            description=(
                f"KITTI-360 {what} drives {', '.join(names)}: image_00 rectified + Velodyne every {step_m:g} m; "
                "northing/easting = y/x of the world frame (GPS/IMU poses.txt)."
            ),
            eval_pairs=tuple(pairs),
        )
        datasets[what] = finish(out / what, header, samples, summary)
    return datasets
