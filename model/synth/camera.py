"""The forward pinhole camera behind the windscreen, rendered by ray casting.

Shading per pixel: albedo x (ambient + sun x cast shadow + point lights) + emission, with distance haze and a sky
gradient; then a filmic tone curve, gamma, and sensor noise (read + shot noise, stronger in the dark).
Camera frame: x right, y down, z forward. Ray directions have z = 1 in the camera frame, so the ray parameter
of a hit is its depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.synth.conditions import Conditions
from model.synth.materials import surface
from model.synth.scene import TownScene

HEADLIGHTS_VEHICLE = np.array([[2.3, 0.75, 0.7], [2.3, -0.75, 0.7]])
LAMP_POWER = 12.0
HEADLIGHT_POWER = 50.0


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])


@dataclass(frozen=True)
class Camera:
    width: int = 320
    height: int = 240
    hfov_deg: float = 80.0
    position: tuple[float, float, float] = (0.75, 0.0, 1.4)  # in the vehicle frame (x forward, y left, z up)
    pitch_deg: float = 3.0  # looking slightly down

    @property
    def fx(self) -> float:
        """Focal length as a fraction of the image width."""
        return 0.5 / np.tan(np.radians(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        """Square pixels: the same focal length in pixels, as a fraction of the height."""
        return self.fx * self.width / self.height

    def camera_to_vehicle(self) -> np.ndarray:
        axes = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])  # columns: camera x, y, z in the vehicle frame
        t = np.eye(4)
        t[:3, :3] = axes @ _rotation_x(np.radians(self.pitch_deg))
        t[:3, 3] = self.position
        return t

    def pixel_rays(self, uv: np.ndarray | None = None) -> np.ndarray:
        """Camera-frame directions (z = 1) through image points `uv` (N x 2, pixels; pixel (0, 0) spans
        [0, 1) x [0, 1)); by default through every pixel centre, row-major (H*W x 3)."""
        if uv is None:
            u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
            uv = np.stack([u.ravel(), v.ravel()], axis=1)
        x = (uv[:, 0] / self.width - 0.5) / self.fx
        y = (uv[:, 1] / self.height - 0.5) / self.fy
        return np.stack([x, y, np.ones(len(x))], axis=1)


def _sky(directions: np.ndarray, cond: Conditions) -> np.ndarray:
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    up = np.clip(d[:, 2], 0, 1)[:, None] ** 0.5
    sky = cond.sky_horizon + (cond.sky_zenith - cond.sky_horizon) * up
    if not cond.night:
        glow = np.clip(np.einsum("ij,j->i", d, cond.sun_dir), 0, 1)[:, None]
        sky = sky + cond.sun_rgb * (0.08 * glow**16 + 2.0 * (glow > np.cos(np.radians(1.5))))
    return sky


def _point_lights(
    p: np.ndarray, n: np.ndarray, lights: np.ndarray, power: float, beam: np.ndarray | None
) -> np.ndarray:
    """Irradiance from point lights (inverse-square, Lambert); `beam` makes them forward-facing spots."""
    total = np.zeros(len(p))
    for light in lights:
        vec = light - p
        d2 = np.einsum("ij,ij->i", vec, vec) + 1.0
        ndl = np.clip(np.einsum("ij,ij->i", n, vec) / np.sqrt(d2), 0, None)
        cone = 1.0 if beam is None else np.clip(-np.einsum("ij,j->i", vec, beam) / np.sqrt(d2), 0, None) ** 12
        total += power * ndl * cone / d2
    return total


def render(
    scene: TownScene, cond: Conditions, camera: Camera, vehicle_to_world: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Render one image: (H x W x 3 uint8 RGB, H x W float32 depth along the optical axis, inf for sky)."""
    cam_to_world = vehicle_to_world @ camera.camera_to_vehicle()
    origin = cam_to_world[:3, 3]
    dirs = np.einsum("ij,kj->ik", camera.pixel_rays(), cam_to_world[:3, :3])  # einsum: BLAS is slow for N x 3
    hits = scene.cast(origin, dirs)
    h = hits.hit
    radiance = np.empty((len(dirs), 3))
    radiance[~h] = _sky(dirs[~h], cond)
    p = origin + hits.t[h, None] * dirs[h]
    n = hits.normal[h]
    surf = surface(
        scene.records_of(hits.triangle[h]),
        p,
        scene.layout,
        cond.foliage_rgb,
        cond.grass_rgb,
        cond.night,
        cond.lit_fraction,
    )
    light = cond.ambient_rgb * (0.65 + 0.35 * n[:, 2:3])
    if cond.sun_rgb.any():
        ndl = np.clip(np.einsum("ij,j->i", n, cond.sun_dir), 0, None)
        facing = ndl > 0
        shadow = np.ones(len(p), bool)
        shadow[facing] = scene.occluded(p[facing] + n[facing] * 0.03, cond.sun_dir)
        light = light + cond.sun_rgb * (ndl * ~shadow)[:, None]
    if cond.night:
        near = scene.lamps[np.argsort(np.linalg.norm(scene.lamps[:, :2] - origin[:2], axis=1))[:12]]
        warm = np.array([1.0, 0.85, 0.6])
        light = light + warm * _point_lights(p, n, near, LAMP_POWER, None)[:, None]
        heads = HEADLIGHTS_VEHICLE @ vehicle_to_world[:3, :3].T + vehicle_to_world[:3, 3]
        light = light + _point_lights(p, n, heads, HEADLIGHT_POWER, vehicle_to_world[:3, 0])[:, None]
    shaded = surf.albedo * light + surf.emission
    distance = hits.t[h] * np.linalg.norm(dirs[h], axis=1)
    haze = (1 - np.exp(-distance / 450.0))[:, None]
    radiance[h] = shaded * (1 - haze) + cond.sky_horizon * haze
    tone = (1 - np.exp(-radiance * cond.exposure)) ** (1 / 2.2)
    noise = rng.normal(0, 1, tone.shape) * cond.noise_sigma * (1 + 1.5 * np.sqrt(tone))
    image = np.clip(np.rint((tone + noise) * 255), 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)
    depth = hits.t.astype(np.float32).reshape(camera.height, camera.width)
    return image, depth
