"""Tiny raw downloads in the real layouts and file formats of KITTI Odometry, Oxford RobotCar, ViViD++, nuScenes
and KITTI-360.

Each writer lays out a few frames exactly as the dataset ships them (folder names, file names, headers, column
orders, binary layouts), with geometry the tests can predict: trajectories made of straight legs driven at a
known speed, images whose colour encodes the viewing ray, and scans of a flat ground plus walls.
"""

from __future__ import annotations

import json
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
from PIL import Image

# ------------------------------------------------------------------------------------------------ shared


def legs_trajectory(legs: list[tuple[float, float]], spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Drive straight legs (heading in radians from north towards east, length in metres), one frame every
    `spacing_m`. Returns (N x 2 northing/easting, N heading)."""
    xy, yaw = [np.zeros(2)], [legs[0][0]]
    for heading, length in legs:
        direction = np.array([np.cos(heading), np.sin(heading)])
        for _ in range(round(length / spacing_m)):
            xy.append(xy[-1] + spacing_m * direction)
            yaw.append(heading)
    return np.array(xy), np.array(yaw)


def ray_image(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """An RGB image whose red and green channels encode the normalised ray (x/z, y/z) of each pixel, so a
    resampled or undistorted copy can be checked against the camera model it claims."""
    u, v = np.meshgrid(np.arange(width) + 0.0, np.arange(height) + 0.0)
    red = np.clip(128 + 100 * (u - cx) / fx, 0, 255)
    green = np.clip(128 + 100 * (v - cy) / fy, 0, 255)
    return np.stack([red, green, np.full_like(red, 60)], axis=-1).astype(np.uint8)


def street_scan(rng: np.random.Generator, points: int = 300) -> np.ndarray:
    """N x 4 float32 Velodyne-style scan (x forward, y left, z up): flat ground 1.73 m below plus two walls."""
    n = points // 3
    ground = np.stack([rng.uniform(3, 40, n), rng.uniform(-10, 10, n), np.full(n, -1.73)], axis=1)
    left = np.stack([rng.uniform(3, 40, n), np.full(n, 8.0), rng.uniform(-1.7, 3, n)], axis=1)
    right = np.stack([rng.uniform(3, 40, n), np.full(n, -8.0), rng.uniform(-1.7, 3, n)], axis=1)
    xyz = np.concatenate([ground, left, right])
    return np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1).astype(np.float32)


# ------------------------------------------------------------------------------------------------ KITTI

# Real calibration of KITTI odometry sequences 00 and 03 (calib.txt of data_odometry_calib.zip).
KITTI_P2 = {
    "00": [718.856, 0, 607.1928, 45.38225, 0, 718.856, 185.2157, -0.1130887, 0, 0, 1, 0.003779761],
    "03": [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884],
}
KITTI_TR = {
    "00": [
        4.276802385584e-04,
        -9.999672484946e-01,
        -8.084491683471e-03,
        -1.198459927713e-02,
        -7.210626507497e-03,
        8.081198471645e-03,
        -9.999413164504e-01,
        -5.403984729748e-02,
        9.999738645903e-01,
        4.859485810390e-04,
        -7.206933692422e-03,
        -2.921968648686e-01,
    ],
    "03": [
        2.347736981471e-04,
        -9.999441545438e-01,
        -1.056347781105e-02,
        -2.796816941295e-03,
        1.044940741659e-02,
        1.056535364138e-02,
        -9.998895741176e-01,
        -7.510879138296e-02,
        9.999453885620e-01,
        1.243653783865e-04,
        1.045130299567e-02,
        -2.721327964059e-01,
    ],
}
KITTI_SIZE = {"00": (1241, 376), "03": (1242, 375)}


def _numbers(values) -> str:
    """Numbers in the devkit's style: space separated, 12-digit scientific notation."""
    return " ".join(f"{v:.12e}" for v in np.ravel(values))


def kitti_scaled_p2(seq: str, scale: float) -> np.ndarray:
    """P2 for images shrunk by `scale`: the pixel rows scale, the camera offset t2 = K^-1 P2[:, 3] stays."""
    return np.diag([scale, scale, 1.0]) @ np.array(KITTI_P2[seq]).reshape(3, 4)


def kitti_pose_rows(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """poses/NN.txt rows: camera 0 (x right, y down, z forward) in the first camera frame, driving on the
    x-z plane with the camera 1.65 m above the ground (y = 0 is the camera height)."""
    rows = []
    for (north, east), heading in zip(xy, yaw):
        forward = np.array([np.sin(heading), 0.0, np.cos(heading)])
        right = np.array([np.cos(heading), 0.0, -np.sin(heading)])
        R = np.stack([right, [0.0, 1.0, 0.0], forward], axis=1)
        rows.append(np.concatenate([R, [[east], [0.0], [north]]], axis=1).ravel())
    return np.array(rows)


def write_kitti_sequence(
    root: Path,
    seq: str,
    xy: np.ndarray,
    yaw: np.ndarray,
    frame_period_s: float = 0.1,
    scale: float = 0.05,
    missing_scans: tuple[int, ...] = (),
    seed: int = 0,
    calib: str = "00",
) -> None:
    """sequences/NN/{image_2, velodyne, calib.txt, times.txt} and poses/NN.txt for one sequence, with the real
    calibration of sequence `calib` ("00" or "03") scaled to images shrunk by `scale`."""
    rng = np.random.default_rng(seed)
    folder = Path(root) / "sequences" / seq
    (folder / "image_2").mkdir(parents=True, exist_ok=True)
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    P2 = kitti_scaled_p2(calib, scale)
    P0 = np.diag([scale, scale, 1.0]) @ np.concatenate(
        [np.array(KITTI_P2[calib]).reshape(3, 4)[:, :3], np.zeros((3, 1))], 1
    )
    P1 = P0.copy()
    P1[0, 3] = -0.54 * P0[0, 0]  # the grey stereo baseline, as in the real files
    P3 = P2.copy()
    P3[0, 3] = -0.47 * P2[0, 0]
    lines = [f"P{i}: {_numbers(P)}" for i, P in enumerate((P0, P1, P2, P3))] + [f"Tr: {_numbers(KITTI_TR[calib])}"]
    (folder / "calib.txt").write_text("\n".join(lines) + "\n")
    (folder / "times.txt").write_text("".join(f"{i * frame_period_s:.6e}\n" for i in range(len(xy))))
    poses_dir = Path(root) / "poses"
    poses_dir.mkdir(parents=True, exist_ok=True)
    (poses_dir / f"{seq}.txt").write_text("".join(_numbers(r) + "\n" for r in kitti_pose_rows(xy, yaw)))
    width, height = (round(s * scale) for s in KITTI_SIZE[calib])
    image = Image.fromarray(ray_image(width, height, P2[0, 0], P2[1, 1], P2[0, 2], P2[1, 2]))
    for frame in range(len(xy)):
        image.save(folder / "image_2" / f"{frame:06d}.png")
        if frame not in missing_scans:
            street_scan(rng).tofile(folder / "velodyne" / f"{frame:06d}.bin")


# ------------------------------------------------------------------------------------------------ Oxford RobotCar

# SDK-style extrinsics "x y z roll pitch yaw" in the vehicle (stereo) frame: x forward, y right, z down.
OXFORD_INS_EXTRINSIC = (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050)
OXFORD_INS_ABOVE_GROUND_M = 0.8
OXFORD_WALL_OFFSET_M = 10.0  # buildings 10 m either side of the lane
OXFORD_LMS_RANGE_M = 50.0
# stereo_narrow_left intrinsics (pixels at 1280 x 960) scaled to 64 x 48 images.
OXFORD_IMAGE = (64, 48)
OXFORD_SCALE = 64 / 1280
OXFORD_PINHOLE = (
    983.044006 * OXFORD_SCALE,
    983.044006 * OXFORD_SCALE,
    643.646973 * OXFORD_SCALE,
    493.378998 * OXFORD_SCALE,
)
OXFORD_DISTORTION_K = 0.1  # radial: distorted = c + (p - c) (1 + k r^2), r in focal lengths


def _se3(x, y, z, roll, pitch, yaw) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def oxford_lms_extrinsic() -> tuple[float, ...]:
    """A push-broom front LMS on the bumper: its scan plane holds the vehicle's lateral axis and a ray 20 deg
    below the forward axis."""
    from scipy.spatial.transform import Rotation

    tilt = np.deg2rad(20.0)
    x_axis = np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    y_axis = np.array([0.0, 1.0, 0.0])
    R = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1)
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return (1.0, 0.0, 1.4, roll, pitch, yaw)


def _sdk_line(values) -> str:
    return " ".join(f"{v:.6f}" for v in values) + "\n"


def write_oxford_sdk(sdk: Path) -> None:
    """extrinsics/{stereo,ins,lms_front}.txt and models/stereo_narrow_left{.txt,_distortion_lut.bin}."""
    (sdk / "extrinsics").mkdir(parents=True, exist_ok=True)
    (sdk / "models").mkdir(parents=True, exist_ok=True)
    (sdk / "extrinsics" / "stereo.txt").write_text(_sdk_line([0, 0, 0, 0, 0, 0]))
    (sdk / "extrinsics" / "ins.txt").write_text(_sdk_line(OXFORD_INS_EXTRINSIC))
    (sdk / "extrinsics" / "lms_front.txt").write_text(_sdk_line(oxford_lms_extrinsic()))
    fx, fy, cx, cy = OXFORD_PINHOLE
    G_camera_image = [[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]  # image z forward = camera x
    (sdk / "models" / "stereo_narrow_left.txt").write_text(
        _sdk_line([fx, fy, cx, cy]) + "".join(_sdk_line(r) for r in G_camera_image)
    )
    width, height = OXFORD_IMAGE
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    r2 = ((u - cx) / fx) ** 2 + ((v - cy) / fy) ** 2
    u_d = cx + (u - cx) * (1 + OXFORD_DISTORTION_K * r2)
    v_d = cy + (v - cy) * (1 + OXFORD_DISTORTION_K * r2)
    np.concatenate([u_d.ravel(), v_d.ravel()]).astype(np.float64).tofile(
        sdk / "models" / "stereo_narrow_left_distortion_lut.bin"
    )


def oxford_bayer_image() -> np.ndarray:
    """A raw GBRG mosaic of the distorted ray image: the undistorted pixel p seen at distorted pixel q is
    found by inverting the radial model by fixed-point iteration."""
    fx, fy, cx, cy = OXFORD_PINHOLE
    width, height = OXFORD_IMAGE
    qv, qu = np.mgrid[0:height, 0:width].astype(np.float64)
    pu, pv = qu.copy(), qv.copy()
    for _ in range(30):
        r2 = ((pu - cx) / fx) ** 2 + ((pv - cy) / fy) ** 2
        pu = cx + (qu - cx) / (1 + OXFORD_DISTORTION_K * r2)
        pv = cy + (qv - cy) / (1 + OXFORD_DISTORTION_K * r2)
    red = np.clip(128 + 100 * (pu - cx) / fx, 0, 255)
    green = np.clip(128 + 100 * (pv - cy) / fy, 0, 255)
    blue = np.full_like(red, 60.0)
    rows, cols = np.indices(red.shape)
    mosaic = np.where((rows % 2 == 1) & (cols % 2 == 0), red, np.where((rows % 2 == 0) & (cols % 2 == 1), blue, green))
    return mosaic.round().astype(np.uint8)


def _cast(
    origin: np.ndarray, directions: np.ndarray, ground_down: float, walls_east: tuple[float, float]
) -> np.ndarray:
    """Distance along each ray (world NED) to the ground plane or a wall; inf where nothing is hit in range."""
    hits = np.full(len(directions), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        candidates = [(ground_down - origin[2]) / directions[:, 2]] + [
            (e - origin[1]) / directions[:, 1] for e in walls_east
        ]
    for t in candidates:
        hits = np.minimum(hits, np.where((t > 0.1) & (t < OXFORD_LMS_RANGE_M), t, np.inf))
    return hits


def write_oxford_run(
    raw: Path,
    run: str,
    start_us: int,
    start_northing: float,
    easting: float,
    heading: float,
    length_m: float = 150.0,
    speed: float = 10.0,
    missing_images: tuple[int, ...] = (),
    street_easting: float | None = None,
) -> None:
    """One run driving straight along a street (walls 10 m either side of `street_easting`, default the run's):
    gps/ins.csv at 20 Hz, lms_front scans
    at 10 Hz ray-cast into the street through the SDK extrinsics, stereo/centre Bayer PNGs at 4 Hz."""
    folder = Path(raw) / run
    for sub in ("gps", "stereo/centre", "lms_front"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    duration_us = int(length_m / speed * 1e6)
    direction = np.array([np.cos(heading), np.sin(heading)])
    ins_down = -60.0
    ground_down = ins_down + OXFORD_INS_ABOVE_GROUND_M

    def position(t_us: np.ndarray) -> np.ndarray:
        d = speed * (np.asarray(t_us) - start_us) * 1e-6
        return np.stack([start_northing + d * direction[0], easting + d * direction[1]], axis=-1)

    ins_t = start_us + np.arange(0, duration_us + 1, 50_000)
    header = (
        "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
        "velocity_north,velocity_east,velocity_down,roll,pitch,yaw\n"
    )
    rows = [
        f"{t},INS_SOLUTION_GOOD,51.76,-1.26,{-ins_down:.3f},{n:.6f},{e:.6f},{ins_down:.3f},30U,"
        f"{speed * direction[0]:.4f},{speed * direction[1]:.4f},0.0,0.0,0.0,{heading:.6f}\n"
        for t, (n, e) in zip(ins_t, position(ins_t))
    ]
    (folder / "gps" / "ins.csv").write_text(header + "".join(rows))

    vehicle_ins = _se3(*OXFORD_INS_EXTRINSIC)
    vehicle_laser = _se3(*oxford_lms_extrinsic())
    angles = np.deg2rad(np.arange(-135.0, 135.5, 1.0))
    scan_t = start_us + np.arange(0, duration_us + 1, 100_000)
    for t, (n, e) in zip(scan_t, position(scan_t)):
        world_body = _se3(n, e, ins_down, 0.0, 0.0, heading)
        world_laser = world_body @ np.linalg.inv(vehicle_ins) @ vehicle_laser
        in_plane = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        rays = in_plane @ world_laser[:3, :3].T
        centre = easting if street_easting is None else street_easting
        walls = (centre - OXFORD_WALL_OFFSET_M, centre + OXFORD_WALL_OFFSET_M)
        r = _cast(world_laser[:3, 3], rays, ground_down, walls)
        hit = np.isfinite(r)
        xy = in_plane[hit, :2] * r[hit, None]
        reflectance = np.where(np.abs(rays[hit, 2] * r[hit] + world_laser[2, 3] - ground_down) < 1e-6, 0.2, 1.0)
        np.column_stack([xy, reflectance]).astype(np.float64).tofile(folder / "lms_front" / f"{t}.bin")
    (folder / "lms_front.timestamps").write_text("".join(f"{t} 1\n" for t in scan_t))

    image_t = start_us + np.arange(0, duration_us + 1, 250_000)
    mosaic = Image.fromarray(oxford_bayer_image(), mode="L")
    for i, t in enumerate(image_t):
        if i not in missing_images:
            mosaic.save(folder / "stereo" / "centre" / f"{t}.png")
    (folder / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in image_t))


# ------------------------------------------------------------------------------------------------ ViViD++

VIVID_LIDAR_TOPIC = "/os1_cloud_node/points"
VIVID_CAMERA_TOPIC = "/rs_front_camera1/color/image_raw/compressed"
# Ouster (x forward, y left, z up) -> camera (x right, y down, z forward), 10 cm left of and 5 cm below it.
VIVID_EXTRINSIC = np.array([[0.0, -1.0, 0.0, -0.1], [0.0, 0.0, -1.0, 0.05], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
METRES_PER_DEGREE_LAT = 111_000.0  # only used to lay the fixture route; the converter projects to UTM


def vivid_raw_jpeg() -> bytes:
    """A 1280 x 720 JPEG as the upside-down camera records it: red top-left quadrant, grey elsewhere (after the
    converter's 180 degree rotation the red quadrant is bottom-right)."""
    import io

    image = np.full((720, 1280, 3), 90, np.uint8)
    image[:360, :640] = (220, 30, 30)
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def vivid_scan(seed: int) -> np.ndarray:
    return street_scan(np.random.default_rng(seed), points=240)


def write_vivid_bag(
    path: Path,
    start_ns: int,
    latitude: float,
    longitude: float,
    heading: float,
    length_m: float = 100.0,
    speed: float = 10.0,
    east_offset_m: float = 0.0,
    gps_hz: float = 10.0,
) -> None:
    """A ROS1 bag with the driving topics: /gps NavSatFix, the front RGB CompressedImage and the Ouster
    PointCloud2 (Ouster point layout: x, y, z, intensity, t, reflectivity, ring, ambient, range; 48 bytes).
    Header stamps are the sensor clock; bag record times lag them by 20 ms, as on a real recorder."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    field = T["sensor_msgs/msg/PointField"]
    ouster_fields = [
        field("x", 0, 7, 1),
        field("y", 4, 7, 1),
        field("z", 8, 7, 1),
        field("intensity", 16, 7, 1),
        field("t", 20, 6, 1),
        field("reflectivity", 24, 4, 1),
        field("ring", 26, 2, 1),
        field("ambient", 28, 4, 1),
        field("range", 32, 6, 1),
    ]

    def header(t_ns: int, seq: int, frame: str):
        return Header(seq, Time(t_ns // 1_000_000_000, t_ns % 1_000_000_000), frame)

    def at(t_ns: int) -> tuple[float, float]:
        d = speed * (t_ns - start_ns) * 1e-9
        north = d * np.cos(heading)
        east = d * np.sin(heading) + east_offset_m
        return latitude + north / METRES_PER_DEGREE_LAT, longitude + east / (
            METRES_PER_DEGREE_LAT * np.cos(np.radians(latitude))
        )

    duration_ns = int(length_m / speed * 1e9)
    jpeg = np.frombuffer(vivid_raw_jpeg(), np.uint8)
    lag = 20_000_000
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as bag:
        gps = bag.add_connection("/gps", "sensor_msgs/msg/NavSatFix", typestore=ts)
        camera = bag.add_connection(VIVID_CAMERA_TOPIC, "sensor_msgs/msg/CompressedImage", typestore=ts)
        lidar = bag.add_connection(VIVID_LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=ts)
        status = T["sensor_msgs/msg/NavSatStatus"](0, 1)
        events = []
        for i, t in enumerate(range(start_ns, start_ns + duration_ns + 1, int(1e9 / gps_hz))):
            lat, lon = at(t)
            msg = T["sensor_msgs/msg/NavSatFix"](header(t, i, "gps"), status, lat, lon, 30.0, np.zeros(9), 0)
            events.append((t + lag, gps, ts.serialize_ros1(msg, msg.__msgtype__)))
        for i, t in enumerate(range(start_ns, start_ns + duration_ns + 1, 100_000_000)):
            image = T["sensor_msgs/msg/CompressedImage"](header(t, i, "camera"), "jpeg", jpeg)
            events.append((t + lag, camera, ts.serialize_ros1(image, image.__msgtype__)))
            scan = vivid_scan(i)
            data = np.zeros((len(scan), 48), np.uint8)
            data[:, 0:12] = scan[:, :3].view(np.uint8).reshape(-1, 12)
            data[:, 16:20] = scan[:, 3:4].view(np.uint8).reshape(-1, 4)
            cloud = T["sensor_msgs/msg/PointCloud2"](
                header(t + 3_000_000, i, "os1_lidar"),
                1,
                len(scan),
                ouster_fields,
                False,
                48,
                48 * len(scan),
                data.ravel(),
                True,
            )
            events.append((t + 3_000_000 + lag, lidar, ts.serialize_ros1(cloud, cloud.__msgtype__)))
        for t, conn, raw in sorted(events, key=lambda e: e[0]):
            bag.write(conn, t, raw)


# ------------------------------------------------------------------------------------------------ nuScenes

# Sensor -> ego calibrations (translation, quaternion w x y z) and CAM_FRONT intrinsics (pixels at 1600 x 900)
# close to two nuScenes cars', rounded; the second car has other intrinsics and mountings.
NUSCENES_RIGS = {
    "car1": {
        "LIDAR_TOP": ([0.943713, 0.0, 1.84023], [0.7077955, -0.0064922, 0.0106462, -0.7063073]),
        "CAM_FRONT": ([1.700791, 0.015946, 1.510958], [0.4998015, -0.5030316, 0.4997798, -0.4973708]),
        "CAM_BACK": ([0.0283260, 0.0034550, 1.579040], [0.5037872, -0.4971170, -0.4959388, 0.5030758]),
        "K": [[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]],
    },
    "car2": {
        "LIDAR_TOP": ([0.985793, 0.0, 1.84019], [0.7067492, -0.0153010, 0.0173975, -0.7070847]),
        "CAM_FRONT": ([1.722006, 0.004755, 1.494913], [0.5077241, -0.4973392, 0.4983717, -0.4964832]),
        "CAM_BACK": ([0.0286597, 0.0045620, 1.567470], [0.5002458, -0.5013020, -0.4974650, 0.5009764]),
        "K": [[1252.813, 0.0, 826.588], [0.0, 1252.813, 469.985], [0.0, 0.0, 1.0]],
    },
}
NUSCENES_SCALE = 0.1  # images of 160 x 90 pixels
NUSCENES_SIZE = (160, 90)
NUSCENES_SAMPLE_PERIOD_US = 500_000  # key frames at 2 Hz
NUSCENES_CAMERA_LAG_US = 12_000  # the CAM_FRONT key frame follows the LIDAR_TOP one
NUSCENES_CAMERA_YAW_RATE = 0.25  # rad/s: the car turns a little between the two key frames


def nuscenes_intrinsics(rig: str) -> np.ndarray:
    """CAM_FRONT K of a rig for the fixture's 160 x 90 images."""
    return np.diag([NUSCENES_SCALE, NUSCENES_SCALE, 1.0]) @ np.array(NUSCENES_RIGS[rig]["K"])


def nuscenes_yaw_quaternion(heading: float) -> list[float]:
    """ego_pose rotation (w, x, y, z) of a car heading `heading` from north (map y) towards east (map x): the ego
    x axis is turned by pi/2 - heading about z from the map's x axis."""
    angle = np.pi / 2 - heading
    return [float(np.cos(angle / 2)), 0.0, 0.0, float(np.sin(angle / 2))]


class NuScenesWriter:
    """A nuScenes download built up log by log and scene by scene, then written by save(): the seven tables the
    converter reads in RAW/<version>/ and the sample files in RAW/samples/ (key frames) and RAW/sweeps/ (one
    LIDAR_TOP sweep per sample, not a key frame). Besides CAM_FRONT and LIDAR_TOP the car has a CAM_BACK whose
    key-frame images are plain blue, so taking the wrong camera shows."""

    def __init__(self, raw: Path, version: str = "v1.0-mini"):
        self.raw, self.version = Path(raw), version
        self.tables: dict[str, list[dict]] = {
            t: [] for t in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")
        }
        self._count = 0
        self.sensors = {
            channel: self._add("sensor", channel=channel, modality=modality)
            for channel, modality in (("CAM_FRONT", "camera"), ("CAM_BACK", "camera"), ("LIDAR_TOP", "lidar"))
        }

    def _add(self, table: str, **row) -> str:
        self._count += 1
        token = f"{self._count:032x}"
        self.tables[table].append({"token": token, **row})
        return token

    def add_log(self, logfile: str, location: str) -> str:
        date = logfile.split("-", 1)[1][:10]
        return self._add("log", logfile=logfile, vehicle=logfile[:4], date_captured=date, location=location)

    def _ego_pose(self, northing: float, easting: float, heading: float, t: int) -> str:
        return self._add(
            "ego_pose", translation=[easting, northing, 0.0], rotation=nuscenes_yaw_quaternion(heading), timestamp=t
        )

    def _sample_data(self, sample: str, channel: str, cs: str, pose: str, t: int, key: bool) -> Path:
        """A sample_data row (the file name as the devkit's: <logfile>__<channel>__<timestamp>) and its folder."""
        camera = channel.startswith("CAM")
        folder, suffix = ("samples" if key else "sweeps"), (".jpg" if camera else ".pcd.bin")
        filename = f"{folder}/{channel}/{self._logfile}__{channel}__{t}{suffix}"
        width, height = NUSCENES_SIZE if camera else (0, 0)
        self._add(
            "sample_data",
            sample_token=sample,
            ego_pose_token=pose,
            calibrated_sensor_token=cs,
            timestamp=t,
            fileformat="jpg" if camera else "pcd",
            is_key_frame=key,
            height=height,
            width=width,
            filename=filename,
            prev="",
            next="",
        )
        (self.raw / filename).parent.mkdir(parents=True, exist_ok=True)
        return self.raw / filename

    def add_scene(
        self,
        log: str,
        name: str,
        description: str,
        xy: np.ndarray,
        yaw: np.ndarray,
        start_us: int,
        rig: str = "car1",
        missing_scans: tuple[int, ...] = (),
        without_camera: tuple[int, ...] = (),
        seed: int = 0,
    ) -> None:
        """One scene: a sample every 0.5 s at each (northing, easting) and heading; its LIDAR_TOP key frame at the
        sample time, its CAM_FRONT and CAM_BACK key frames NUSCENES_CAMERA_LAG_US later at their own ego pose
        (driven on at the speed to the next sample and turned a little), and a LIDAR_TOP sweep 0.25 s later."""
        rng = np.random.default_rng(seed)
        self._logfile = next(r["logfile"] for r in self.tables["log"] if r["token"] == log)
        spec, K = NUSCENES_RIGS[rig], nuscenes_intrinsics(rig)
        cs = {
            channel: self._add(
                "calibrated_sensor",
                sensor_token=self.sensors[channel],
                translation=spec[channel][0],
                rotation=spec[channel][1],
                camera_intrinsic=K.tolist() if channel.startswith("CAM") else [],
            )
            for channel in ("CAM_FRONT", "CAM_BACK", "LIDAR_TOP")
        }
        scene = self._add("scene", log_token=log, name=name, description=description, nbr_samples=len(xy))
        front = Image.fromarray(ray_image(*NUSCENES_SIZE, K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        back = Image.new("RGB", NUSCENES_SIZE, (20, 20, 230))
        xy = np.asarray(xy, dtype=np.float64)
        lag_s, period_s = NUSCENES_CAMERA_LAG_US * 1e-6, NUSCENES_SAMPLE_PERIOD_US * 1e-6
        for i, ((north, east), heading) in enumerate(zip(xy, yaw)):
            t = start_us + i * NUSCENES_SAMPLE_PERIOD_US
            following = min(i + 1, len(xy) - 1)
            step = xy[following] - xy[max(following - 1, 0)]
            sample = self._add("sample", timestamp=t, scene_token=scene, prev="", next="")
            pose = self._ego_pose(north, east, heading, t)
            scan = self._sample_data(sample, "LIDAR_TOP", cs["LIDAR_TOP"], pose, t, True)
            if i not in missing_scans:
                nuscenes_scan(rng).tofile(scan)
            if i not in without_camera:
                (n, e), tc = xy[i] + step / period_s * lag_s, t + NUSCENES_CAMERA_LAG_US
                pose = self._ego_pose(float(n), float(e), heading + NUSCENES_CAMERA_YAW_RATE * lag_s, tc)
                front.save(self._sample_data(sample, "CAM_FRONT", cs["CAM_FRONT"], pose, tc, True), quality=95)
                back.save(self._sample_data(sample, "CAM_BACK", cs["CAM_BACK"], pose, tc + 1, True), quality=95)
            ts = t + NUSCENES_SAMPLE_PERIOD_US // 2
            sweep = self._sample_data(
                sample, "LIDAR_TOP", cs["LIDAR_TOP"], self._ego_pose(north, east, heading, ts), ts, False
            )
            nuscenes_scan(rng, points=90).tofile(sweep)

    def save(self) -> Path:
        folder = self.raw / self.version
        folder.mkdir(parents=True, exist_ok=True)
        for table, rows in self.tables.items():
            (folder / f"{table}.json").write_text(json.dumps(rows, indent=0))
        return folder


def nuscenes_scan(rng: np.random.Generator, points: int = 300) -> np.ndarray:
    """N x 5 float32 LIDAR_TOP scan (x right, y forward, z up; intensity 0-255, ring): the street of
    street_scan turned into LIDAR_TOP's axes."""
    street = street_scan(rng, points)
    ring = rng.integers(0, 32, len(street)).astype(np.float32)
    return np.stack([-street[:, 1], street[:, 0], street[:, 2], street[:, 3] * 255, ring], axis=1).astype(np.float32)


# ------------------------------------------------------------------------------------------------ KITTI-360

# calibration/ close to KITTI-360's published files (rounded): perspective camera 0 and the Velodyne.
KITTI360_P_RECT_00 = [552.554261, 0.0, 682.049453, 0.0, 0.0, 552.554261, 238.769549, 0.0, 0.0, 0.0, 1.0, 0.0]
KITTI360_R_RECT_00 = [0.999974, -0.007141, -8.9e-05, 0.007141, 0.999969, -0.003247, 0.000112, 0.003247, 0.999995]
KITTI360_CAM_TO_VELO = [
    0.04307104361, -0.08829286498, 0.995162929, 0.8043914418,
    -0.999004371, 0.007784614041, 0.04392796942, 0.2993489574,
    -0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824,
]  # fmt: skip
KITTI360_CAM_TO_POSE_00 = [
    0.0371783278, -0.0986182135, 0.9944306009, 1.5752681039,
    0.9992675562, -0.0053553387, -0.0378902567, 0.0043914093,
    0.0090621821, 0.9951108181, 0.0983468786, -0.6500000000,
]  # fmt: skip
KITTI360_SIZE = (1408, 376)
KITTI360_SCALE = 1 / 8  # images of 176 x 47 pixels
KITTI360_START = datetime(2013, 5, 28, 8, 46, 2, 949999)  # image_00/timestamps.txt of frame 0 (to the microsecond)
KITTI360_ORIGIN = (3000.0, 1000.0, 115.0)  # northing, easting, altitude of the fixture's streets in the world frame


def _keyed(key: str, values) -> str:
    return f"{key}: " + " ".join(f"{v:.6e}" for v in np.ravel(values))


def kitti360_scaled_p_rect() -> np.ndarray:
    return np.diag([KITTI360_SCALE, KITTI360_SCALE, 1.0]) @ np.array(KITTI360_P_RECT_00).reshape(3, 4)


def write_kitti360_calibration(raw: Path) -> None:
    """calibration/{perspective.txt, calib_cam_to_velo.txt, calib_cam_to_pose.txt} as shipped (perspective.txt
    with its calib_time line and the unrectified camera models), P_rect scaled to the fixture's images."""
    folder = Path(raw) / "calibration"
    folder.mkdir(parents=True, exist_ok=True)
    P0 = kitti360_scaled_p_rect()
    P1 = P0.copy()
    P1[0, 3] = -0.60 * P0[0, 0]  # the stereo baseline
    size = [round(s * KITTI360_SCALE) for s in KITTI360_SIZE]
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, P in (("00", P0), ("01", P1)):
        lines += [
            _keyed(f"S_{cam}", [1392 * KITTI360_SCALE, 512 * KITTI360_SCALE]),
            _keyed(f"K_{cam}", [P[0, 0] * 1.4, 0, P[0, 2], 0, P[1, 1] * 1.4, P[1, 2], 0, 0, 1]),
            _keyed(f"D_{cam}", [-0.37, 0.21, 0.001, 0.0004, -0.07]),
            _keyed(f"R_{cam}", np.eye(3)),
            _keyed(f"T_{cam}", [0.0, 0.0, 0.0] if cam == "00" else [-0.6, 0.0, 0.0]),
            _keyed(f"S_rect_{cam}", size),
            _keyed(f"R_rect_{cam}", KITTI360_R_RECT_00 if cam == "00" else np.eye(3)),
            _keyed(f"P_rect_{cam}", P),
        ]
    (folder / "perspective.txt").write_text("\n".join(lines) + "\n")
    (folder / "calib_cam_to_velo.txt").write_text(" ".join(f"{v:.10f}" for v in KITTI360_CAM_TO_VELO) + "\n")
    (folder / "calib_cam_to_pose.txt").write_text(
        "".join(_keyed(f"image_0{i}", KITTI360_CAM_TO_POSE_00) + "\n" for i in range(4))
    )


def kitti360_imu_poses(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """N x 4 x 4 GPS/IMU -> world poses (x east, y north, z up; the IMU x axis forward) of a level car at
    (northing, easting) relative to KITTI360_ORIGIN, heading `yaw` from north towards east."""
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    for k, ((north, east), heading) in enumerate(zip(xy, yaw)):
        angle = np.pi / 2 - heading
        poses[k, :3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        poses[k, :3, 3] = [KITTI360_ORIGIN[1] + east, KITTI360_ORIGIN[0] + north, KITTI360_ORIGIN[2]]
    return poses


def write_kitti360_drive(
    raw: Path,
    drive: str,
    xy: np.ndarray,
    yaw: np.ndarray,
    first_pose: int = 3,
    missing_scans: tuple[int, ...] = (),
    timestamps: bool = True,
    seed: int = 0,
) -> None:
    """One drive: every frame's image_00/data_rect PNG and Velodyne scan, poses.txt and cam0_to_world.txt from
    frame `first_pose` on (the first frames of a real drive have no pose), image_00/timestamps.txt at 10 Hz."""
    rng = np.random.default_rng(seed)
    name = f"2013_05_28_drive_{drive}_sync"
    images = Path(raw) / "data_2d_raw" / name / "image_00" / "data_rect"
    scans = Path(raw) / "data_3d_raw" / name / "velodyne_points" / "data"
    poses_dir = Path(raw) / "data_poses" / name
    for folder in (images, scans, poses_dir):
        folder.mkdir(parents=True, exist_ok=True)
    P = kitti360_scaled_p_rect()
    size = tuple(round(s * KITTI360_SCALE) for s in KITTI360_SIZE)
    image = Image.fromarray(ray_image(*size, P[0, 0], P[1, 1], P[0, 2], P[1, 2]))
    for frame in range(len(xy)):
        image.save(images / f"{frame:010d}.png")
        if frame not in missing_scans:
            street_scan(rng).tofile(scans / f"{frame:010d}.bin")
    if timestamps:
        lines = [(KITTI360_START + timedelta(seconds=f * 0.1)).strftime("%Y-%m-%d %H:%M:%S.%f") for f in range(len(xy))]
        (images.parent / "timestamps.txt").write_text("".join(f"{line}872\n" for line in lines))  # nanoseconds
    imu = kitti360_imu_poses(xy, yaw)
    cam_to_pose = np.vstack([np.array(KITTI360_CAM_TO_POSE_00).reshape(3, 4), [0, 0, 0, 1]])
    rect = np.eye(4)
    rect[:3, :3] = np.array(KITTI360_R_RECT_00).reshape(3, 3)
    frames = range(first_pose, len(xy))
    (poses_dir / "poses.txt").write_text("".join(f"{f} " + _numbers(imu[f][:3]) + "\n" for f in frames))
    (poses_dir / "cam0_to_world.txt").write_text(
        "".join(f"{f} " + _numbers(imu[f] @ cam_to_pose @ np.linalg.inv(rect)) + "\n" for f in frames)
    )
