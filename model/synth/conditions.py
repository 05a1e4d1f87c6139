"""Per-run conditions: lighting (sun, overcast, dusk, night), season (foliage colour) and parked cars.

Radiance is linear RGB; the camera tone-maps it. Night has only a faint ambient term: the scene is lit by the
vehicle's headlights and the street lamps (point lights), and some windows are lit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.synth.world import CAR_COLOURS, MeshBuilder, World, add_car

CONDITIONS = ("day", "night", "overcast", "dusk")  # run i gets CONDITIONS[i % 4]
SEASONS = {
    "summer": ([0.16, 0.36, 0.1], [0.2, 0.38, 0.12]),
    "spring": ([0.3, 0.5, 0.15], [0.25, 0.45, 0.15]),
    "autumn": ([0.55, 0.3, 0.08], [0.3, 0.33, 0.13]),
}


@dataclass(frozen=True)
class Conditions:
    name: str
    season: str
    sun_dir: np.ndarray  # unit vector towards the sun (world frame)
    sun_rgb: np.ndarray
    ambient_rgb: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    exposure: float
    noise_sigma: float  # sensor read noise (of the 0..1 output); shot noise scales with it too
    night: bool  # headlights, street lamps and lit windows on
    lit_fraction: float
    foliage_rgb: np.ndarray
    grass_rgb: np.ndarray


def _sun(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def make_conditions(name: str, rng: np.random.Generator) -> Conditions:
    season = str(rng.choice(list(SEASONS)))
    foliage, grass = (np.array(c) for c in SEASONS[season])
    azimuth = rng.uniform(0, 360)
    if name == "day":
        sun, sun_rgb, ambient = (
            _sun(rng.uniform(30, 65), azimuth),
            np.array([1.0, 0.97, 0.9]) * rng.uniform(1.8, 2.5),
            np.array([0.45, 0.5, 0.6]),
        )
        zenith, horizon, exposure, noise, night, lit = [0.25, 0.45, 0.85], [0.7, 0.8, 0.92], 1.0, 0.012, False, 0.0
    elif name == "overcast":
        sun, sun_rgb, ambient = (
            _sun(rng.uniform(30, 60), azimuth),
            np.array([1.0, 1.0, 1.0]) * 0.25,
            np.array([0.95, 0.95, 1.0]),
        )
        zenith, horizon, exposure, noise, night, lit = [0.62, 0.64, 0.67], [0.8, 0.8, 0.82], 1.0, 0.015, False, 0.0
    elif name == "dusk":
        sun, sun_rgb, ambient = (
            _sun(rng.uniform(3, 10), azimuth),
            np.array([1.0, 0.55, 0.28]) * rng.uniform(1.6, 2.2),
            np.array([0.25, 0.22, 0.35]),
        )
        zenith, horizon, exposure, noise, night, lit = [0.2, 0.22, 0.45], [0.95, 0.55, 0.3], 1.2, 0.02, False, 0.15
    elif name == "night":
        sun, sun_rgb, ambient = _sun(-30, azimuth), np.zeros(3), np.array([0.0015, 0.0017, 0.0025])
        zenith, horizon, exposure, noise, night, lit = (
            [0.0008, 0.001, 0.002],
            [0.004, 0.004, 0.007],
            1.0,
            0.02,
            True,
            0.35,
        )
    else:
        raise ValueError(f"unknown condition {name!r}; expected one of {', '.join(CONDITIONS)}")
    return Conditions(
        name,
        season,
        sun,
        sun_rgb,
        ambient,
        np.array(zenith),
        np.array(horizon),
        exposure,
        noise,
        night,
        lit,
        foliage,
        grass,
    )


def parked_cars(world: World, rng: np.random.Generator, occupancy: float = 0.45) -> tuple[np.ndarray, MeshBuilder]:
    """This run's parked cars: which kerbside slots are taken (bool per slot) and their meshes."""
    taken = rng.random(len(world.parking_slots)) < occupancy
    colours = CAR_COLOURS[rng.integers(len(CAR_COLOURS), size=len(taken))]
    jitter = rng.uniform(-0.8, 0.8, size=len(taken))  # cars never park exactly on the slot centre
    b = MeshBuilder()
    for i in np.flatnonzero(taken):
        x, y, along_y = world.parking_slots[i]
        if along_y:
            y += jitter[i]
        else:
            x += jitter[i]
        add_car(b, x, y, bool(along_y), colours[i], key=1_000_000 + int(i))
    return taken, b
