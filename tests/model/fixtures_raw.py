"""Tiny raw downloads in the real layouts and file formats of KITTI Odometry, Oxford RobotCar and ViViD++.

Each writer lays out a few frames exactly as the dataset ships them (folder names, file names, headers, column
orders, binary layouts), with geometry the tests can predict: trajectories made of straight legs driven at a
known speed, images whose colour encodes the viewing ray, and scans of a flat ground plus walls.
"""

from __future__ import annotations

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
        t = np.where((t > 0.1) & (t < OXFORD_LMS_RANGE_M), t, np.inf)
        hits = np.minimum(hits, t)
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
