"""The spinning roof LiDAR: beams x azimuth steps over 360 degrees, range noise, dropout and intensity.

LiDAR frame: x forward, y left, z up (the vehicle's axes), origin at the sensor. Vertical fields of view follow
real sensors: 16 beams +-15 deg (VLP-16), 32 beams +10.67..-30.67 deg (HDL-32E), 64 beams +2..-24.8 deg (HDL-64E).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from model.synth.conditions import Conditions
from model.synth.materials import surface
from model.synth.scene import TownScene

VERTICAL_FOV_DEG = {16: (15.0, -15.0), 32: (10.67, -30.67), 64: (2.0, -24.8)}


@dataclass(frozen=True)
class Lidar:
    beams: int = 32
    azimuth_steps: int = 1024
    max_range_m: float = 100.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.02
    dropout: float = 0.03
    height_m: float = 1.85  # above the road, above the vehicle origin

    def __post_init__(self) -> None:
        if self.beams not in VERTICAL_FOV_DEG:
            raise ValueError(f"beams must be one of {', '.join(map(str, VERTICAL_FOV_DEG))}, got {self.beams}")

    def lidar_to_vehicle(self) -> np.ndarray:
        t = np.eye(4)
        t[2, 3] = self.height_m
        return t

    def directions(self) -> np.ndarray:
        """Unit ray directions in the LiDAR frame, azimuth-major (one firing of all beams per column)."""
        return _directions(self.beams, self.azimuth_steps)


@lru_cache(maxsize=4)
def _directions(beams: int, azimuth_steps: int) -> np.ndarray:
    top, bottom = VERTICAL_FOV_DEG[beams]
    el = np.radians(np.linspace(top, bottom, beams))
    az = np.radians(np.arange(azimuth_steps) * 360.0 / azimuth_steps)
    az, el = np.meshgrid(az, el, indexing="ij")
    directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    directions.flags.writeable = False  # shared between scans
    return directions


def scan(
    scene: TownScene, cond: Conditions, lidar: Lidar, vehicle_to_world: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """One sweep: N x 4 float32 (x, y, z, intensity in [0, 1]) in the LiDAR frame."""
    to_world = vehicle_to_world @ lidar.lidar_to_vehicle()
    local = lidar.directions()
    dirs = np.einsum("ij,kj->ik", local, to_world[:3, :3])
    hits = scene.cast(to_world[:3, 3], dirs)
    rng_noise = rng.normal(0, lidar.range_noise_m, len(local))
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, dirs))
    # Grazing returns are weak and drop out more often, as do a few random ones.
    drop = rng.random(len(local)) < lidar.dropout + 0.5 * np.clip(0.15 - cos_inc, 0, None) / 0.15
    keep = hits.hit & ~drop & (hits.t > lidar.min_range_m) & (hits.t < lidar.max_range_m)
    r = hits.t[keep] + rng_noise[keep]
    p_world = to_world[:3, 3] + hits.t[keep, None] * dirs[keep]
    surf = surface(
        scene.records_of(hits.triangle[keep]),
        p_world,
        scene.layout,
        cond.foliage_rgb,
        cond.grass_rgb,
        cond.night,
        cond.lit_fraction,
    )
    intensity = surf.reflectivity * (0.35 + 0.65 * cos_inc[keep]) + rng.normal(0, 0.02, len(r))
    points = np.concatenate([local[keep] * r[:, None], np.clip(intensity, 0, 1)[:, None]], axis=1)
    return points.astype(np.float32)
