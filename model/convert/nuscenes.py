"""nuScenes -> place datasets: one per location, its logs as the runs (the same streets driven on other days).

The download, as the devkit lays it out (the tables of the nuScenes schema, JSON lists of rows keyed by `token`):

    RAW/<version>/sensor.json              channel (CAM_FRONT, LIDAR_TOP, ...) of each sensor
    RAW/<version>/calibrated_sensor.json   sensor_token; sensor -> ego: translation, rotation (quaternion w, x, y, z),
                                           camera_intrinsic (3 x 3 pixels; images come undistorted)
    RAW/<version>/sample_data.json         per file: sample_token, calibrated_sensor_token, ego_pose_token,
                                           timestamp (microseconds), filename, is_key_frame, width, height
    RAW/<version>/ego_pose.json            ego -> global at a sample_data's timestamp: translation, rotation
    RAW/<version>/sample.json, scene.json, log.json   sample -> scene -> log (logfile, location)
    RAW/samples/CAM_FRONT/*.jpg            front camera, 1600 x 900
    RAW/samples/LIDAR_TOP/*.pcd.bin        float32 x, y, z, intensity, ring per point (x right, y forward, z up)

<version> is e.g. v1.0-mini or v1.0-trainval (--version; default: the only folder of RAW holding scene.json).
Sensors are found through the tables only: channel -> sensor -> calibrated_sensor rows -> sample_data rows. A
sample (2 Hz) is its CAM_FRONT and LIDAR_TOP key frames (is_key_frame); samples lacking either, or their files (a
partial download of the blobs), are skipped and counted. Images are copied as JPEG; clouds keep x, y, z and the
intensity as published (0-255) and drop the ring.

Calibration: global is the metric map frame of the log's location (ego_pose z is 0: the localisation is planar).
The devkit projects a LiDAR point through both key frames' ego poses (map_pointcloud_to_image):
    T_cam<-lidar = inv(T_ego<-cam) inv(T_global<-ego(t_cam)) T_global<-ego(t_lidar) T_ego<-lidar,  pixel ~ K T p.
The dataset has one calibration: E_ref = inv(T_ego<-cam) T_ego<-lidar of the location's first sample (the
reference rig, no motion) after turning LIDAR_TOP's axes into the project's (x forward, y left, z up); K of that
sample normalised by its width and height. Every scan is written as inv(E_ref) T_cam<-lidar p: the reference
LiDAR held rigidly to the camera at the camera's time, so E_ref projects it exactly as the devkit projects the raw
scan (the correction is what the car drives and turns between the two key frames' timestamps plus any difference
between the vehicles' calibrations). Images whose intrinsics differ from the reference are resampled into it.

Positions: the LiDAR at its key frame (T_global<-ego(t_lidar) T_ego<-lidar): northing = global y, easting =
global x (we take the map's y axis as north; only differences are used), height = its global z (the mounting
height, as ego_pose z is 0); yaw = heading of the ego x axis (forward) from northing towards easting;
timestamp_us = the LIDAR_TOP key frame's. Condition: "night" or "rain" where the scene description says so.

Protocol (nuScenes has none in the paper; these are the values of the others): per log a sample every 5 m of
travel (--step-m; the log's scenes in time order), positives within 20 m and |yaw difference| < 0.5 rad
(--positive-m, --yaw-rad), training positives within 10 m and negatives beyond 25 m; every ordered pair of logs
is evaluated. Test regions: boxes in the map frame from --regions FILE, a YAML list of {location, name, northing,
easting, half_size_m} (an entry without location applies to every location); without it a dataset has none (it
trains, `vxp split` gives it validation boxes, `vxp eval` needs test regions). Each location converted
(--location; default every location of log.json that has a usable sample) becomes OUT/<location>.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from model.convert.common import (
    Summary,
    finish,
    pinhole_calibration,
    read_region_boxes,
    require_dir,
    require_file,
    rigid,
    sample_by_distance,
    transform_points,
    write_pinhole_image,
)
from model.data.format import Calibration, Header, PlaceDataset, Region, Sample, Thresholds, save_cloud
from model.errors import DatasetError

CAMERA, LIDAR = "CAM_FRONT", "LIDAR_TOP"
# The columns read from each table (the schema's names); a row without one is an error naming the table.
FIELDS = {
    "sensor": ("token", "channel"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "sample_data": (
        "token",
        "sample_token",
        "calibrated_sensor_token",
        "ego_pose_token",
        "timestamp",
        "filename",
        "is_key_frame",
    ),
    "ego_pose": ("token", "translation", "rotation"),
    "sample": ("token", "timestamp", "scene_token"),
    "scene": ("token", "log_token"),
    "log": ("token", "logfile", "location"),
}
POINT_VALUES = 5  # x, y, z, intensity, ring
# LIDAR_TOP (x right, y forward, z up) -> the project's LiDAR frame (x forward, y left, z up).
LIDAR_TO_CLOUD = rigid(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))
STEP_M = 5.0
POSITIVE_M = 20.0
YAW_RAD = 0.5
REGION_HALF_SIZE_M = 50.0
TRAIN = Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5)


# --------------------------------------------------------------------------------------------- tables


class Tables:
    """The version folder's tables, indexed by token, every row checked for the columns the converter reads."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.rows = {name: self._read(name) for name in FIELDS}

    def path(self, name: str) -> Path:
        return self.folder / f"{name}.json"

    def _read(self, name: str) -> dict[str, dict]:
        path = require_file(self.path(name), f"the nuScenes {name} table (a JSON list of rows)")
        try:
            rows = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path}:{err.lineno}: invalid JSON: {err.msg}") from None
        if not isinstance(rows, list):
            raise DatasetError(f"{path}: expected a JSON list of rows, got a {type(rows).__name__}")
        table = {}
        for i, row in enumerate(rows):
            missing = [f for f in FIELDS[name] if f not in row] if isinstance(row, dict) else list(FIELDS[name])
            if missing:
                raise DatasetError(f"{path}: row {i + 1} has no {', '.join(missing)}")
            table[row["token"]] = row
        return table

    def get(self, name: str, token: str, referrer: str, row: dict, key: str) -> dict:
        """The `name` row that `row` of table `referrer` points at through its column `key`."""
        found = self.rows[name].get(token)
        if found is None:
            raise DatasetError(
                f"{self.path(referrer)}: row {row['token']}: {key} {token!r} is not in {self.path(name).name}"
            )
        return found

    def calibrations_of(self, channel: str) -> set[str]:
        """Tokens of the calibrated_sensor rows of the sensor with this channel."""
        sensors = {t for t, r in self.rows["sensor"].items() if r["channel"] == channel}
        if not sensors:
            found = ", ".join(sorted({str(r["channel"]) for r in self.rows["sensor"].values()})) or "none"
            raise DatasetError(f"{self.path('sensor')}: no sensor with channel {channel!r} (found {found})")
        calibrated = {t for t, r in self.rows["calibrated_sensor"].items() if r["sensor_token"] in sensors}
        if not calibrated:
            raise DatasetError(f"{self.path('calibrated_sensor')}: no row for the {channel} sensor")
        return calibrated


def pose_matrix(row: dict, path: Path) -> np.ndarray:
    """A row's translation and rotation (quaternion w, x, y, z) as the 4 x 4 transform it describes."""
    try:
        t = np.asarray(row["translation"], dtype=np.float64)
        q = np.asarray(row["rotation"], dtype=np.float64)
    except (TypeError, ValueError):
        t = q = np.zeros(0)
    if t.shape != (3,) or q.shape != (4,) or not np.all(np.isfinite(np.concatenate([t, q]))) or not q.any():
        raise DatasetError(
            f"{path}: row {row['token']}: expected translation [x, y, z] and rotation [w, x, y, z], "
            f"got {row['translation']!r} and {row['rotation']!r}"
        )
    w, x, y, z = q
    return rigid(Rotation.from_quat([x, y, z, w]).as_matrix(), t)


def intrinsic_matrix(row: dict, path: Path) -> np.ndarray:
    try:
        K = np.asarray(row["camera_intrinsic"], dtype=np.float64)
    except (TypeError, ValueError):
        K = np.zeros(0)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(
            f"{path}: row {row['token']}: camera_intrinsic must be a 3 x 3 matrix in pixels, "
            f"got {row['camera_intrinsic']!r}"
        )
    return K


def find_version(raw: Path, version: str | None) -> Path:
    if version is not None:
        return require_dir(raw / version, "the nuScenes tables (scene.json, sample.json, sample_data.json, ...)")
    found = sorted(p.name for p in require_dir(raw, "a nuScenes download").iterdir() if (p / "scene.json").is_file())
    if len(found) != 1:
        what = f"several ({', '.join(found)}): pass --version" if found else "none"
        raise DatasetError(f"{raw}: expected one table folder such as v1.0-mini/ holding scene.json, found {what}")
    return raw / found[0]


def read_regions(path: Path) -> list[tuple[str | None, Region]]:
    """--regions FILE: a YAML list of {location, name, northing, easting[, half_size_m]} in the map frame (a box
    without a location applies to every location)."""
    return read_region_boxes(path, "location", lambda value: None if value is None else str(value), REGION_HALF_SIZE_M)


# --------------------------------------------------------------------------------------------- key frames


@dataclass
class KeyFrame:
    """One sample's CAM_FRONT and LIDAR_TOP key frames with everything the conversion needs."""

    run: str
    location: str
    condition: str
    timestamp_us: int
    image: Path
    scan: Path
    image_size: tuple[int, int]
    K: np.ndarray
    ego_from_camera: np.ndarray
    ego_from_lidar: np.ndarray
    global_from_ego_camera: np.ndarray
    global_from_ego_lidar: np.ndarray

    def camera_from_lidar(self) -> np.ndarray:
        """The devkit's chain: lidar -> ego (lidar time) -> global -> ego (camera time) -> camera."""
        return (
            np.linalg.inv(self.ego_from_camera)
            @ np.linalg.inv(self.global_from_ego_camera)
            @ self.global_from_ego_lidar
            @ self.ego_from_lidar
        )

    def static_extrinsic(self) -> np.ndarray:
        """Project cloud frame -> camera for this rig without motion between the key frames."""
        return np.linalg.inv(self.ego_from_camera) @ self.ego_from_lidar @ np.linalg.inv(LIDAR_TO_CLOUD)

    def calibration(self, lidar_to_camera: np.ndarray) -> Calibration:
        return pinhole_calibration(self.K, *self.image_size, lidar_to_camera)

    def lidar_in_global(self) -> np.ndarray:
        return self.global_from_ego_lidar @ self.ego_from_lidar


def _condition(scene: dict) -> str:
    text = str(scene.get("description", "")).lower()
    return "night" if "night" in text else "rain" if "rain" in text else "day"


def _image_size(row: dict, path: Path) -> tuple[int, int]:
    size = (row.get("width"), row.get("height"))
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise DatasetError(f"{path}: row {row['token']}: a camera row needs positive width and height, got {size}")
    return size


def key_frames(raw: Path, tables: Tables, summary_of: dict[str, Summary]) -> list[KeyFrame]:
    """Every sample with both key frames and both files, in time order; what is skipped is counted per run."""
    channel_of = {token: channel for channel in (CAMERA, LIDAR) for token in tables.calibrations_of(channel)}
    by_sample: dict[str, dict[str, dict]] = {}
    for sd in tables.rows["sample_data"].values():
        channel = channel_of.get(sd["calibrated_sensor_token"])
        if channel is not None and sd["is_key_frame"] is True:
            by_sample.setdefault(sd["sample_token"], {})[channel] = sd
    sd_path, cs_path, pose_path = tables.path("sample_data"), tables.path("calibrated_sensor"), tables.path("ego_pose")
    frames = []
    for sample in sorted(tables.rows["sample"].values(), key=lambda r: r["timestamp"]):
        scene = tables.get("scene", sample["scene_token"], "sample", sample, "scene_token")
        log = tables.get("log", scene["log_token"], "scene", scene, "log_token")
        run, location = str(log["logfile"] or log["token"]), str(log["location"])
        summary = summary_of.setdefault(location, Summary(f"nuscenes-{location}"))
        pair = by_sample.get(sample["token"], {})
        missing = [c for c in (CAMERA, LIDAR) if c not in pair]
        if missing:
            summary.skip(run, f"no {' or '.join(missing)} key frame")
            continue
        cam, lidar = pair[CAMERA], pair[LIDAR]
        image, scan = raw / cam["filename"], raw / lidar["filename"]
        if not image.is_file() or not scan.is_file():
            summary.skip(run, f"{CAMERA} image missing" if not image.is_file() else f"{LIDAR} scan missing")
            continue
        cam_cs = tables.get(
            "calibrated_sensor", cam["calibrated_sensor_token"], "sample_data", cam, "calibrated_sensor_token"
        )
        lidar_cs = tables.get(
            "calibrated_sensor", lidar["calibrated_sensor_token"], "sample_data", lidar, "calibrated_sensor_token"
        )
        cam_pose = tables.get("ego_pose", cam["ego_pose_token"], "sample_data", cam, "ego_pose_token")
        lidar_pose = tables.get("ego_pose", lidar["ego_pose_token"], "sample_data", lidar, "ego_pose_token")
        frames.append(
            KeyFrame(
                run=run,
                location=location,
                condition=_condition(scene),
                timestamp_us=int(lidar["timestamp"]),
                image=image,
                scan=scan,
                image_size=_image_size(cam, sd_path),
                K=intrinsic_matrix(cam_cs, cs_path),
                ego_from_camera=pose_matrix(cam_cs, cs_path),
                ego_from_lidar=pose_matrix(lidar_cs, cs_path),
                global_from_ego_camera=pose_matrix(cam_pose, pose_path),
                global_from_ego_lidar=pose_matrix(lidar_pose, pose_path),
            )
        )
    return frames


# --------------------------------------------------------------------------------------------- conversion


def read_scan(path: Path) -> np.ndarray:
    """A LIDAR_TOP .pcd.bin: N x 5 float32 (x, y, z, intensity, ring)."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % POINT_VALUES:
        raise DatasetError(f"{path}: {raw.size} float32 values, not (x, y, z, intensity, ring) per point")
    return raw.reshape(-1, POINT_VALUES)


def ground_pose(frame: KeyFrame) -> tuple[float, float, float, float]:
    """(northing, easting, height, yaw) of the module docstring."""
    lidar = frame.lidar_in_global()
    forward = frame.global_from_ego_lidar[:3, 0]
    return float(lidar[1, 3]), float(lidar[0, 3]), float(lidar[2, 3]), float(np.arctan2(forward[0], forward[1]))


def choose(frames: list[KeyFrame], step_m: float, summary: Summary) -> list[KeyFrame]:
    """Per run, the key frames every `step_m` metres of travel (a repeated timestamp is skipped)."""
    chosen = []
    for run in sorted({f.run for f in frames}):
        run_frames = [f for f in frames if f.run == run]
        stamps = np.array([f.timestamp_us for f in run_frames])
        first = np.zeros(len(stamps), dtype=bool)
        first[np.unique(stamps, return_index=True)[1]] = True
        summary.skip(run, "repeated LIDAR_TOP timestamp", int((~first).sum()))
        xy = np.array([ground_pose(f)[:2] for f in run_frames])
        chosen.extend(run_frames[i] for i in sample_by_distance(xy, step_m, 0.0, first))
    return chosen


def write_sample(frame: KeyFrame, out: Path, ref: Calibration) -> Sample:
    folder = out / "runs" / frame.run
    image = folder / "images" / f"{frame.timestamp_us}{frame.image.suffix.lower()}"
    cloud = folder / "clouds" / f"{frame.timestamp_us}.bin"
    write_pinhole_image(frame.image, image, frame.calibration(frame.static_extrinsic()), ref)
    points = read_scan(frame.scan)[:, :4]
    save_cloud(cloud, transform_points(np.linalg.inv(ref.extrinsic()) @ frame.camera_from_lidar(), points))
    northing, easting, height, yaw = ground_pose(frame)
    return Sample(
        frame.run, frame.timestamp_us, northing, easting, height, yaw, image.resolve(), cloud.resolve(), frame.condition
    )


def convert_nuscenes(
    raw: Path,
    out: Path,
    version: str | None = None,
    locations: tuple[str, ...] | None = None,
    regions: list[tuple[str | None, Region]] | None = None,
    step_m: float = STEP_M,
    positive_m: float = POSITIVE_M,
    yaw_rad: float | None = YAW_RAD,
) -> dict[str, PlaceDataset]:
    """Convert the download's locations (default: all) into OUT/<location>; `regions` are (location or None for
    every location, box in the map frame)."""
    raw, out = Path(raw), Path(out)
    tables = Tables(find_version(raw, version))
    known = sorted({str(r["location"]) for r in tables.rows["log"].values()})
    for location in list(locations or ()) + [loc for loc, _ in regions or () if loc is not None]:
        if location not in known:
            raise DatasetError(f"{tables.path('log')}: no log at location {location!r} (found {', '.join(known)})")
    summaries: dict[str, Summary] = {}
    frames = key_frames(raw, tables, summaries)
    datasets = {}
    for location in locations or known:
        summary = summaries.setdefault(location, Summary(f"nuscenes-{location}"))
        chosen = choose([f for f in frames if f.location == location], step_m, summary)
        if not chosen:
            skipped = sum(summary.skipped.values())
            message = f"no usable {CAMERA} + {LIDAR} sample at location {location!r} ({skipped} samples skipped)"
            if locations:
                raise DatasetError(f"{tables.folder}: {message}")
            print(f"nuscenes-{location}: {message}; not written")  # e.g. its blobs are not downloaded
            continue
        ref = chosen[0].calibration(chosen[0].static_extrinsic())
        samples = [
            write_sample(f, out / location, ref)
            for f in tqdm(chosen, desc=f"nuscenes {location}", unit="sample", leave=False)
        ]
        header = Header(
            name=f"nuscenes-{location}",
            calibration=ref,
            train=TRAIN,
            eval=Thresholds(positive_m=positive_m, yaw_rad=yaw_rad or None),
            test_regions=tuple(r for loc, r in regions or () if loc in (None, location)),
            runs=tuple(sorted({f.run for f in chosen})),
            cloud_frame=f"{LIDAR} of the reference rig at the {CAMERA} key frame: x forward, y left, z up, metres",
            description=(
                f"nuScenes {tables.folder.name} at {location}: {CAMERA} + {LIDAR} key frames every {step_m:g} m, "
                "one run per log; northing/easting = map y/x."
            ),
        )
        if not header.test_regions:
            print(f"nuscenes-{location}: no test regions (pass --regions FILE to evaluate on this dataset)")
        datasets[location] = finish(out / location, header, samples, summary)
    if not datasets:
        raise DatasetError(f"{tables.folder}: no usable {CAMERA} + {LIDAR} sample at any location (files missing?)")
    return datasets
