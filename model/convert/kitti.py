"""KITTI Odometry -> place dataset, with the paper's revisit protocol.

The download, as the odometry devkit's readme lays it out:

    RAW/sequences/NN/image_2/NNNNNN.png   left colour camera (rectified)
    RAW/sequences/NN/velodyne/NNNNNN.bin  float32 x, y, z, reflectance (Velodyne frame: x forward, y left, z up)
    RAW/sequences/NN/calib.txt            "P0: 12 numbers" .. "P3: ..." (3 x 4, rectified), "Tr: 12 numbers"
                                          (Velodyne -> rectified camera 0)
    RAW/sequences/NN/times.txt            seconds since the start of the sequence, one line per frame
    RAW/poses/NN.txt                      per frame the 3 x 4 row-major pose of camera 0 in the camera-0 frame
                                          of the first frame (ground truth only for 00-10)

Camera: image_2 with P2 = K2 [I | t2] (camera 2 sits t2 away from the rectified camera 0), so the LiDAR to
camera extrinsic is T_cam2_cam0 @ Tr; intrinsics K2 normalised by the image size.

Metric frame (an assumption: KITTI's poses carry no geo-reference): northing = z and easting = x of the first
camera-0 frame (its forward and right axes), height = -y; yaw is the heading of the optical axis measured from
northing towards easting. Sequences are separate drives with their own origins, so sequence k is shifted by
k * 10 km in easting: different drives never overlap and positives stay within one drive.

Protocol (docs/reference.md#kitti-odometry): train on 03-10 plus 00/02 outside the test regions; queries and
database every 20 m, the queries starting 5 m in; a positive within 20 m, |yaw difference| < 0.5 rad and at
least 10 s older than the query. A sequence with test regions is written as two runs, "NN" (database, from 0 m) and
"NN_query" (from 5 m), so a (query run, database run) evaluator finds the revisits through the time rule.

Test regions: the release gives sequence 00's four boxes (+-50 m) in the release's UTM frame. We assume that
frame differs from the poses frame above only by a translation: `--release-origin EASTING NORTHING` says where
the first camera-0 pose of 00 lies in it. Boxes for any sequence (02's are not given) can be given
in the poses frame with `--regions FILE`, a YAML list of {sequence, name, northing, easting, half_size_m}.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from model.convert.common import (
    Summary,
    finish,
    read_region_boxes,
    require_dir,
    require_file,
    rigid,
    sample_by_distance,
    transform_points,
    write_pinhole_image,
)
from model.data.format import Calibration, Header, PlaceDataset, Region, Sample, Thresholds, load_cloud, save_cloud
from model.errors import DatasetError

PAPER_SEQUENCES = tuple(f"{i:02d}" for i in range(11))
SEQUENCE_SPACING_M = 10_000.0  # easting shift between drives; every KITTI drive stays within 5 km of its start
STEP_M = 20.0
QUERY_OFFSET_M = 5.0
REGION_HALF_SIZE_M = 50.0
# Sequence 00's test-region centres (easting, northing) in the release's UTM frame (docs/reference.md#kitti-odometry).
RELEASE_CENTRES_00 = ((613180.0, 4116330.0), (613050.0, 4116230.0), (613050.0, 4116570.0), (613135.0, 4116455.0))
TRAIN = Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5)
EVAL = Thresholds(positive_m=20.0, yaw_rad=0.5, min_time_gap_s=10.0)


# --------------------------------------------------------------------------------------------- file formats


def parse_calib(path: Path, keys: dict[str, int] | None = None,
                expected: str = "KITTI calibration (P0-P3 and Tr lines)") -> dict[str, np.ndarray]:
    """A "KEY: numbers" calibration file (KITTI's calib.txt and calib/*.txt, KITTI-360's perspective.txt). With
    `keys` (name -> count of numbers) only those lines are read, each count checked, and every other line (such as
    KITTI-360's calib_time) is skipped; without, every non-empty line must be "KEY: numbers"."""
    values: dict[str, np.ndarray] = {}
    for number, line in enumerate(require_file(path, expected).read_text().splitlines(), 1):
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not line.strip() or (keys is not None and (not sep or key not in keys)):
            continue
        try:
            if not sep:
                raise ValueError
            values[key] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{path}:{number}: expected 'KEY: numbers', got {line[:60]!r}") from None
        if keys is not None and values[key].size != keys[key]:
            raise DatasetError(f"{path}:{number}: {key} has {values[key].size} numbers, expected {keys[key]}")
    missing = [k for k in keys or {} if k not in values]
    if missing:
        raise DatasetError(f"{path}: no {', '.join(missing)} line")
    return values


def _matrix(calib: dict[str, np.ndarray], key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    if key not in calib:
        raise DatasetError(f"{path}: no {key!r} line (found {', '.join(calib) or 'none'})")
    if calib[key].size != shape[0] * shape[1]:
        raise DatasetError(f"{path}: {key} has {calib[key].size} numbers, expected {shape[0] * shape[1]}")
    return calib[key].reshape(shape)


def homogeneous(matrix_3x4_or_3x3: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    rows, cols = matrix_3x4_or_3x3.shape
    T[:rows, :cols] = matrix_3x4_or_3x3
    return T


def camera2_from_cam0(P2: np.ndarray) -> np.ndarray:
    """T_cam2_cam0: P2 = K2 [I | t2] projects rectified camera-0 coordinates, so t2 = K2^-1 P2[:, 3]."""
    return rigid(np.eye(3), np.linalg.solve(P2[:, :3], P2[:, 3]))


def odometry_lidar_to_camera2(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """Velodyne -> camera 2 for the odometry calib.txt: T_cam2_cam0 @ Tr."""
    return camera2_from_cam0(_matrix(calib, "P2", (3, 4), path)) @ homogeneous(_matrix(calib, "Tr", (3, 4), path))


def object_lidar_to_camera2(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """Velodyne -> camera 2 for the object benchmark: T_cam2_rect @ R0_rect @ Tr_velo_to_cam."""
    P2 = _matrix(calib, "P2", (3, 4), path)
    R0 = homogeneous(_matrix(calib, "R0_rect", (3, 3), path))
    return camera2_from_cam0(P2) @ R0 @ homogeneous(_matrix(calib, "Tr_velo_to_cam", (3, 4), path))


def camera2_calibration(
    calib: dict[str, np.ndarray], lidar_to_camera: np.ndarray, width: int, height: int, path: Path
) -> Calibration:
    """Normalised intrinsics of image_2 (K2 from P2 divided by the image size) with the given extrinsic."""
    K = _matrix(calib, "P2", (3, 4), path)[:, :3]
    return Calibration(
        image_width=width,
        image_height=height,
        fx=float(K[0, 0] / width),
        fy=float(K[1, 1] / height),
        cx=float(K[0, 2] / width),
        cy=float(K[1, 2] / height),
        lidar_to_camera=tuple(tuple(float(v) for v in row) for row in lidar_to_camera),
    )


def read_rows(path: Path, width: int, expected: str) -> np.ndarray:
    """A text file of `width` numbers per line (times.txt: 1, poses/NN.txt: 12)."""
    rows = []
    for number, line in enumerate(require_file(path, expected).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            raise DatasetError(f"{path}:{number}: not a number in {line[:60]!r}") from None
        if len(row) != width:
            raise DatasetError(f"{path}:{number}: expected {width} numbers, got {len(row)}")
        rows.append(row)
    if not rows:
        raise DatasetError(f"{path}: empty; expected {expected}")
    return np.array(rows, dtype=np.float64)


def poses_to_ground(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """N x 12 camera-0 poses -> (N x 2 northing/easting, N height, N yaw) in the frame of the module docstring."""
    T = poses.reshape(-1, 3, 4)
    xy = np.stack([T[:, 2, 3], T[:, 0, 3]], axis=1)
    forward = T[:, :, 2]  # optical axis (camera z) in the first frame
    return xy, -T[:, 1, 3], np.arctan2(forward[:, 0], forward[:, 2])


# --------------------------------------------------------------------------------------------- test regions


def _box(name: str, northing: float, easting: float, half: float) -> Region:
    return Region(name, northing - half, northing + half, easting - half, easting + half)


def release_regions(origin_easting: float, origin_northing: float) -> list[tuple[str, Region]]:
    """Sequence 00's four release boxes moved into the poses frame (release frame = poses frame + origin)."""
    return [
        ("00", _box(f"00_{i + 1}", n - origin_northing, e - origin_easting, REGION_HALF_SIZE_M))
        for i, (e, n) in enumerate(RELEASE_CENTRES_00)
    ]


def read_regions(path: Path) -> list[tuple[str, Region]]:
    """--regions FILE: a YAML list of {sequence, name, northing, easting[, half_size_m]} in the poses frame."""
    return read_region_boxes(path, "sequence", lambda value: f"{int(value):02d}", REGION_HALF_SIZE_M)  # type: ignore[return-value]


def _shifted(region: Region, seq: str) -> Region:
    shift = int(seq) * SEQUENCE_SPACING_M
    return Region(
        region.name, region.northing_min, region.northing_max, region.easting_min + shift, region.easting_max + shift
    )


# --------------------------------------------------------------------------------------------- conversion


@dataclass
class Sequence:
    """One sequence's parsed metadata."""

    name: str
    folder: Path
    calibration: Calibration
    times: np.ndarray
    xy: np.ndarray
    height: np.ndarray
    yaw: np.ndarray

    def image(self, frame: int) -> Path:
        return self.folder / "image_2" / f"{frame:06d}.png"

    def scan(self, frame: int) -> Path:
        return self.folder / "velodyne" / f"{frame:06d}.bin"


def read_sequence(raw: Path, seq: str) -> Sequence:
    folder = require_dir(raw / "sequences" / seq, f"sequence {seq} (image_2/, velodyne/, calib.txt, times.txt)")
    require_dir(folder / "image_2", "the left colour images NNNNNN.png (data_odometry_color.zip)")
    require_dir(folder / "velodyne", "the Velodyne scans NNNNNN.bin (data_odometry_velodyne.zip)")
    calib_path = folder / "calib.txt"
    calib = parse_calib(calib_path)
    times = read_rows(folder / "times.txt", 1, "one timestamp in seconds per frame")[:, 0]
    poses_path = raw / "poses" / f"{seq}.txt"
    poses = read_rows(poses_path, 12, f"the ground-truth poses of sequence {seq} (data_odometry_poses.zip, 00-10 only)")
    if len(poses) != len(times):
        raise DatasetError(f"{poses_path}: {len(poses)} poses but {folder / 'times.txt'} has {len(times)} frames")
    first = next(iter(sorted((folder / "image_2").glob("*.png"))), None)
    if first is None:
        raise DatasetError(f"{folder / 'image_2'}: no NNNNNN.png images")
    with Image.open(first) as im:
        width, height = im.size
    calibration = camera2_calibration(calib, odometry_lidar_to_camera2(calib, calib_path), width, height, calib_path)
    xy, z, yaw = poses_to_ground(poses)
    xy[:, 1] += int(seq) * SEQUENCE_SPACING_M
    return Sequence(seq, folder, calibration, times, xy, z, yaw)


def _write_cloud(source: Path, target: Path, own: Calibration, ref: Calibration) -> None:
    """Copy, or move the scan into the reference LiDAR frame (inv(E_ref) @ E_own) so that the one calibration
    of the dataset projects it exactly as its own sequence's calibration would."""
    to_ref = np.linalg.inv(ref.extrinsic()) @ own.extrinsic()
    if np.allclose(to_ref, np.eye(4), atol=1e-9):
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
        return
    save_cloud(target, transform_points(to_ref, load_cloud(source)))


def _write_run(seq: Sequence, run: str, frames: np.ndarray, out: Path, ref: Calibration) -> list[Sample]:
    samples = []
    for frame in tqdm(frames, desc=f"kitti {run}", unit="frame", leave=False):
        image = out / "runs" / run / "images" / f"{frame:06d}.png"
        cloud = out / "runs" / run / "clouds" / f"{frame:06d}.bin"
        write_pinhole_image(seq.image(frame), image, seq.calibration, ref)
        _write_cloud(seq.scan(frame), cloud, seq.calibration, ref)
        samples.append(
            Sample(
                run=run,
                timestamp_us=round(seq.times[frame] * 1e6),
                northing=float(seq.xy[frame, 0]),
                easting=float(seq.xy[frame, 1]),
                height=float(seq.height[frame]),
                yaw=float(seq.yaw[frame]),
                image=image.resolve(),
                cloud=cloud.resolve(),
            )
        )
    return samples


def convert_kitti(
    raw: Path,
    out: Path,
    sequences: tuple[str, ...] = PAPER_SEQUENCES,
    regions: list[tuple[str, Region]] | None = None,
) -> PlaceDataset:
    """Convert KITTI Odometry sequences; `regions` are (sequence, box in that sequence's poses frame)."""
    raw, out = Path(raw), Path(out)
    require_dir(raw / "sequences", "the KITTI odometry 'sequences/NN/' folders")
    require_dir(raw / "poses", "the ground-truth 'poses/NN.txt' files (data_odometry_poses.zip)")
    regions = regions or []
    unknown = sorted({s for s, _ in regions} - set(sequences))
    if unknown:
        raise DatasetError(f"test regions given for sequence(s) {', '.join(unknown)} that are not being converted")
    parsed = [read_sequence(raw, seq) for seq in sequences]
    ref = parsed[0].calibration
    summary = Summary("kitti-odometry")
    samples: list[Sample] = []
    runs: list[str] = []
    for seq in parsed:
        frames = np.arange(len(seq.times))
        has_image = np.array([seq.image(f).is_file() for f in frames], dtype=bool)
        has_scan = np.array([seq.scan(f).is_file() for f in frames], dtype=bool)
        summary.skip(seq.name, "image_2/NNNNNN.png missing", int((~has_image).sum()))
        summary.skip(seq.name, "velodyne/NNNNNN.bin missing", int((has_image & ~has_scan).sum()))
        valid = has_image & has_scan
        plan = [(seq.name, 0.0)]
        if any(s == seq.name for s, _ in regions):
            plan.append((f"{seq.name}_query", QUERY_OFFSET_M))
        for run, offset in plan:
            chosen = sample_by_distance(seq.xy, STEP_M, offset, valid)
            if len(chosen):  # a run without a single usable frame is left out (its frames are in the summary)
                samples.extend(_write_run(seq, run, chosen, out, ref))
                runs.append(run)
    header = Header(
        name="kitti-odometry",
        calibration=ref,
        train=TRAIN,
        eval=EVAL,
        test_regions=tuple(_shifted(r, s) for s, r in regions),
        runs=tuple(runs),
        cloud_frame=f"lidar (Velodyne of sequence {parsed[0].name}): x forward, y left, z up, metres",
        description=(
            "KITTI Odometry, image_2 + Velodyne every 20 m (queries from 5 m); northing/easting = z/x of the first "
            f"camera-0 pose, sequence k shifted by k x {SEQUENCE_SPACING_M:.0f} m in easting."
        ),
    )
    return finish(out, header, samples, summary)
