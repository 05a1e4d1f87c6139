"""Training augmentations of the reference, in plain torch (torchvision does not import beside this torch build).

Images (stage 1): ColorJitter(brightness 0.1, contrast 0.1, saturation 0.1, hue 0.1) and
RandomAffine(+-5 deg, translate 0.1), same semantics as torchvision's transforms.
Clouds (stage 3): random rigid transform (+-1.5 m, yaw +-10 deg, pitch/roll +-2 deg), and the joint mirror of
image and cloud with p = 0.5 (image horizontal flip, cloud y -> -y).
All take an explicit torch.Generator so a run is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class ImageAugmentConfig:
    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.1
    hue: float = 0.1
    rotation_deg: float = 5.0
    translate: float = 0.1


@dataclass(frozen=True)
class CloudAugmentConfig:
    translation_m: float = 1.5
    yaw_deg: float = 10.0
    pitch_roll_deg: float = 2.0
    mirror_p: float = 0.5


def _uniform(g: torch.Generator, low: float, high: float) -> float:
    return float(torch.empty(()).uniform_(low, high, generator=g))


def _grayscale(image: torch.Tensor) -> torch.Tensor:
    r, g, b = image.unbind(-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def _rgb_to_hsv(image: torch.Tensor) -> torch.Tensor:
    r, g, b = image.unbind(-3)
    maxc, _ = image.max(dim=-3)
    minc, _ = image.min(dim=-3)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    safe = delta.clamp_min(1e-12)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, maxc], dim=-3)


def _hsv_to_rgb(image: torch.Tensor) -> torch.Tensor:
    h, s, v = image.unbind(-3)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.to(torch.int64) % 6
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = torch.zeros_like(image)
    for k, (r, g, b) in enumerate(choices):
        mask = i == k
        out[0][mask], out[1][mask], out[2][mask] = r[mask], g[mask], b[mask]
    return out


def color_jitter(image: torch.Tensor, cfg: ImageAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """3 x H x W float in [0, 1]; factors drawn as torchvision's ColorJitter, applied in a random order."""
    order = torch.randperm(4, generator=g).tolist()
    for op in order:
        if op == 0 and cfg.brightness > 0:
            image = image * _uniform(g, 1 - cfg.brightness, 1 + cfg.brightness)
        elif op == 1 and cfg.contrast > 0:
            mean = _grayscale(image).mean()
            image = (image - mean) * _uniform(g, 1 - cfg.contrast, 1 + cfg.contrast) + mean
        elif op == 2 and cfg.saturation > 0:
            gray = _grayscale(image)
            image = (image - gray) * _uniform(g, 1 - cfg.saturation, 1 + cfg.saturation) + gray
        elif op == 3 and cfg.hue > 0:
            hsv = _rgb_to_hsv(image.clamp(0, 1))
            hsv[0] = (hsv[0] + _uniform(g, -cfg.hue, cfg.hue)) % 1.0
            image = _hsv_to_rgb(hsv)
        image = image.clamp(0, 1)
    return image


def random_affine(image: torch.Tensor, cfg: ImageAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """Rotation about the centre and translation (fractions of the size); uncovered pixels become black."""
    _, h, w = image.shape
    angle = math.radians(_uniform(g, -cfg.rotation_deg, cfg.rotation_deg))
    tx = _uniform(g, -cfg.translate, cfg.translate) * 2  # affine_grid works in [-1, 1] normalised coordinates
    ty = _uniform(g, -cfg.translate, cfg.translate) * 2
    cos, sin = math.cos(angle), math.sin(angle)
    # Inverse map (output -> input) in normalised coordinates, with the aspect ratio taken into account.
    theta = torch.tensor([[cos, sin * h / w, -tx], [-sin * w / h, cos, -ty]], dtype=image.dtype).unsqueeze(0)
    grid = F.affine_grid(theta, [1, 3, h, w], align_corners=False)
    return F.grid_sample(image.unsqueeze(0), grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


def augment_image(image: torch.Tensor, cfg: ImageAugmentConfig, g: torch.Generator) -> torch.Tensor:
    return random_affine(color_jitter(image, cfg, g), cfg, g)


def _rotation(yaw: float, pitch: float, roll: float) -> torch.Tensor:
    cy, sy, cp, sp, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    rz = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = torch.tensor([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def random_rigid(points: torch.Tensor, cfg: CloudAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """N x C points (x, y, z first): a random rotation about the LiDAR origin and a random translation."""
    pr = math.radians(cfg.pitch_roll_deg)
    rot = _rotation(
        math.radians(_uniform(g, -cfg.yaw_deg, cfg.yaw_deg)), _uniform(g, -pr, pr), _uniform(g, -pr, pr)
    ).to(points.dtype)
    shift = torch.empty(3).uniform_(-cfg.translation_m, cfg.translation_m, generator=g).to(points.dtype)
    out = points.clone()
    out[:, :3] = points[:, :3] @ rot.T + shift
    return out


def joint_mirror(image: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror a place: the image flipped left-right and the cloud's y axis negated (LiDAR y points left)."""
    mirrored = points.clone()
    mirrored[:, 1] = -points[:, 1]
    return image.flip(-1), mirrored
