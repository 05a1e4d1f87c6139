"""The synthetic town generator: world, route, runs under changing conditions, both sensors, dataset on disk.

Output folder (a place dataset, model/data/format.py, plus files outside the format):

    dataset.yaml, runs/<run>/samples.csv, images/, clouds/   the place dataset; positions carry GPS noise
    runs/<run>/truth.csv         noise-free truth per sample: timestamp_us, image_s, image_northing, image_easting,
                                 image_yaw (the camera's vehicle pose), scan_s, scan_northing, scan_easting, scan_yaw
                                 (the LiDAR's vehicle pose) and scan_offset_m (scan_s - image_s along the route)
    runs/<run>/conditions.yaml   the run's condition, season, sun direction and occupied parking slots
    synth_config.yaml            the fully resolved configuration that produced the folder
    contact_sheet.png            trajectory map and samples with projected LiDAR points

As in Oxford RobotCar and ViViD++, camera and LiDAR are not synchronised: each sample's scan is taken
`scan_offset_m` (uniform in +-scan_offset_m) along the route from its image. The same seed gives the same bytes.
"""

from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml
from PIL import Image
from tqdm import tqdm

from model.data.contact_sheet import write_contact_sheet
from model.data.format import Calibration, Header, Region, Sample, Thresholds, read_dataset, save_cloud, write_dataset
from model.synth.camera import Camera, render
from model.synth.conditions import CONDITIONS, Conditions, make_conditions, parked_cars
from model.synth.lidar import Lidar, scan
from model.synth.route import Drive, Route, build_route, make_drive, vehicle_to_world
from model.synth.scene import TownScene
from model.synth.world import TownSpec, World, build_world

EPOCH_US = 1_700_000_000_000_000
DAY_US = 86_400_000_000
YAW_CONVENTION = "yaw: heading in radians, counter-clockwise from east; northing = world y, easting = world x"


@dataclass(frozen=True)
class SynthConfig:
    preset: str
    seed: int
    town: TownSpec
    camera: Camera = field(default_factory=Camera)
    lidar: Lidar = field(default_factory=Lidar)
    runs: int = 4
    samples_per_run: int = 300
    spacing_m: float = 5.0
    scan_offset_m: float = 5.0  # the scan is taken uniformly within this distance along the route from the image
    gps_noise_m: float = 1.0  # slowly varying bias of this amplitude plus white noise of half this sigma
    gps_yaw_noise_rad: float = 0.02
    max_lateral_m: float = 1.5
    heading_noise_rad: float = 0.03
    test_regions: int = 4
    test_share: float = 0.15  # share of the route inside test regions
    speed_mps: float = 8.0
    parked_occupancy: float = 0.45

    def route_length_m(self) -> float:
        return self.samples_per_run * self.spacing_m + 2 * self.scan_offset_m + 10.0


PRESETS = {
    "tiny": SynthConfig(
        "tiny",
        0,
        TownSpec(2, 2, 22.0, 26.0, 25.0, park_share=0.0, lookalike_share=0.0, towers=1),
        camera=Camera(128, 96),
        lidar=Lidar(beams=16, azimuth_steps=512),
        runs=2,
        samples_per_run=32,
    ),
    # Towns a bit smaller than the route, so that it covers every street and then revisits some.
    "small": SynthConfig("small", 0, TownSpec(4, 3, 45.0, 65.0), runs=4, samples_per_run=300),
    "full": SynthConfig("full", 0, TownSpec(6, 6, 45.0, 75.0, towers=4), runs=8, samples_per_run=1000),
}


def preset(name: str, seed: int = 0, **overrides: object) -> SynthConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], seed=seed, **overrides)


def calibration(camera: Camera, lidar: Lidar) -> Calibration:
    """The true rig calibration: normalised intrinsics and the LiDAR-to-camera extrinsic."""
    lidar_to_camera = np.linalg.inv(camera.camera_to_vehicle()) @ lidar.lidar_to_vehicle()
    return Calibration(
        camera.width,
        camera.height,
        float(camera.fx),
        float(camera.fy),
        0.5,
        0.5,
        tuple(tuple(float(v) for v in row) for row in lidar_to_camera),
    )


def place_test_regions(
    route: Route, span: tuple[float, float], count: int, share: float, min_half_m: float
) -> tuple[Region, ...]:
    """`count` square boxes centred on evenly spaced route points, sized so that about `share` of the driven
    span lies inside (PointNetVLAD/Oxford protocol: test places are held out of training)."""
    inside_span = (route.s >= span[0]) & (route.s <= span[1])
    pts = route.xy[inside_span]
    centres, _ = route.at(span[0] + (np.arange(count) + 0.5) / count * (span[1] - span[0]))

    def covered(half: float) -> float:
        near = (np.abs(pts[:, None, :] - centres[None]) <= half).all(-1).any(1)
        return float(near.mean())

    lo, hi = min_half_m, 200.0
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if covered(mid) < share else (lo, mid)
    half = max(min_half_m, lo)
    return tuple(
        Region(f"test_{i}", float(c[1] - half), float(c[1] + half), float(c[0] - half), float(c[0] + half))
        for i, c in enumerate(centres)
    )


@dataclass(frozen=True)
class Town:
    """Everything shared by the runs: the world, the route and the test regions."""

    config: SynthConfig
    world: World
    route: Route
    regions: tuple[Region, ...]


@dataclass(frozen=True)
class RunSetup:
    name: str
    index: int
    conditions: Conditions
    drive: Drive
    parked: np.ndarray  # bool per parking slot
    scene: TownScene
    gps_phase: np.ndarray
    gps_wavelength: np.ndarray


def build_town(config: SynthConfig) -> Town:
    world = build_world(config.town, np.random.default_rng([config.seed, 0]))
    route = build_route(world.layout, config.route_length_m(), np.random.default_rng([config.seed, 1]))
    span = (0.0, config.samples_per_run * config.spacing_m + 5.0)
    regions = place_test_regions(route, span, config.test_regions, config.test_share, min_half_m=1.2 * config.spacing_m)
    return Town(config, world, route, regions)


def setup_run(town: Town, index: int) -> RunSetup:
    cfg = town.config
    rng = np.random.default_rng([cfg.seed, 2, index])
    name = CONDITIONS[index % len(CONDITIONS)]
    cond = make_conditions(name, rng)
    drive = make_drive(town.route, rng, cfg.max_lateral_m, cfg.heading_noise_rad)
    taken, cars = parked_cars(town.world, rng, cfg.parked_occupancy)
    return RunSetup(
        f"run{index:02d}",
        index,
        cond,
        drive,
        taken,
        TownScene(town.world, cars),
        rng.uniform(0, 2 * np.pi, 2),
        rng.uniform(150, 300, 2),
    )


def gps(run: RunSetup, s: float, pose: np.ndarray, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """Measured (x, y, z, yaw): truth + slowly varying bias + white noise."""
    bias = cfg.gps_noise_m * np.sin(2 * np.pi * s / run.gps_wavelength + run.gps_phase)
    white = rng.normal(0, cfg.gps_noise_m / 2, 3)
    return np.array(
        [
            pose[0] + bias[0] + white[0],
            pose[1] + bias[1] + white[1],
            white[2],
            wrap(pose[2] + rng.normal(0, cfg.gps_yaw_noise_rad)),
        ]
    )


def wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _write_truth(path: Path, rows: list[list[object]]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        [
            "timestamp_us",
            "image_s",
            "image_northing",
            "image_easting",
            "image_yaw",
            "scan_s",
            "scan_northing",
            "scan_easting",
            "scan_yaw",
            "scan_offset_m",
        ]
    )
    writer.writerows(rows)
    path.write_text(buf.getvalue(), encoding="utf-8")


def _yaml_ready(value: object) -> object:
    if isinstance(value, dict):
        return {k: _yaml_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_yaml_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _yaml_ready(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _generate_run(town: Town, run: RunSetup, out: Path, bar: tqdm) -> list[Sample]:
    cfg = town.config
    run_dir = out / "runs" / run.name
    (run_dir / "images").mkdir(parents=True, exist_ok=True)
    samples, truth = [], []
    for k in range(cfg.samples_per_run):
        rng = np.random.default_rng([cfg.seed, 3, run.index, k])
        s_image = run.drive.start_m + k * cfg.spacing_m
        s_scan = float(np.clip(s_image + rng.uniform(-cfg.scan_offset_m, cfg.scan_offset_m), 0, town.route.length))
        image_pose, scan_pose = run.drive.pose(np.array([s_image, s_scan]))
        image, _ = render(run.scene, run.conditions, cfg.camera, vehicle_to_world(image_pose), rng)
        cloud = scan(run.scene, run.conditions, cfg.lidar, vehicle_to_world(scan_pose), rng)
        timestamp = EPOCH_US + run.index * DAY_US + round(s_image / cfg.speed_mps * 1e6)
        image_path, cloud_path = run_dir / "images" / f"{timestamp}.png", run_dir / "clouds" / f"{timestamp}.bin"
        Image.fromarray(image).save(image_path, format="PNG", compress_level=3)
        save_cloud(cloud_path, cloud)
        x, y, z, yaw = gps(run, s_image, image_pose, cfg, rng)
        samples.append(
            Sample(
                run.name,
                timestamp,
                float(y),
                float(x),
                float(z),
                float(yaw),
                image_path,
                cloud_path,
                run.conditions.name,
            )
        )
        truth.append(
            [
                timestamp,
                repr(s_image),
                repr(float(image_pose[1])),
                repr(float(image_pose[0])),
                repr(wrap(image_pose[2])),
                repr(s_scan),
                repr(float(scan_pose[1])),
                repr(float(scan_pose[0])),
                repr(wrap(scan_pose[2])),
                repr(s_scan - s_image),
            ]
        )
        bar.update(1)
    _write_truth(run_dir / "truth.csv", truth)
    c = run.conditions
    info = {
        "condition": c.name,
        "season": c.season,
        "sun_elevation_deg": float(np.degrees(np.arcsin(c.sun_dir[2]))),
        "sun_azimuth_deg": float(np.degrees(np.arctan2(c.sun_dir[1], c.sun_dir[0]))),
        "parked_slots": np.flatnonzero(run.parked).tolist(),
    }
    (run_dir / "conditions.yaml").write_text(yaml.safe_dump(info, sort_keys=False, width=120), encoding="utf-8")
    return samples


def generate(config: SynthConfig, out: Path | str, progress: bool = True) -> Path:
    """Generate the town into `out` (created); returns the dataset folder."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    town = build_town(config)
    names = [f"run{i:02d}" for i in range(config.runs)]
    header = Header(
        name=f"synth-{config.preset}-seed{config.seed}",
        calibration=calibration(config.camera, config.lidar),
        train=Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5),
        eval=Thresholds(positive_m=20.0, yaw_rad=0.5),
        test_regions=town.regions,
        runs=tuple(names),
        description=f"VXP synthetic town, preset {config.preset}, seed {config.seed}. {YAW_CONVENTION}.",
    )
    samples: list[Sample] = []
    with tqdm(total=config.runs * config.samples_per_run, desc="synth", unit="sample", disable=not progress) as bar:
        for i in range(config.runs):
            samples += _generate_run(town, setup_run(town, i), out, bar)
    write_dataset(out, header, samples)
    (out / "synth_config.yaml").write_text(
        yaml.safe_dump(_yaml_ready(asdict(config)), sort_keys=False, width=120), encoding="utf-8"
    )
    write_contact_sheet(read_dataset(out), out / "contact_sheet.png")
    return out
