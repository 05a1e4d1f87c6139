"""Training augmentations (docs/reference.md#augmentation), in plain torch (torchvision does not import beside this
torch build).

Images (stage 1): ColorJitter(brightness 0.1, contrast 0.1, saturation 0.1, hue 0.1) and
RandomAffine(+-5 deg, translate 0.1), same semantics as torchvision's transforms.
Clouds (stage 3): random rigid transform (+-1.5 m, yaw +-10 deg, pitch/roll +-2 deg), and the joint mirror of
image and cloud with p = 0.5 (image horizontal flip, cloud y -> -y).
Scans (stage 2, not in the paper or its release; off unless a preset sets it): point dropout and intensity scaling,
which leave every kept point where it was, so the voxels still project onto the pixels whose features they regress.
Cut-outs (LIP-Loc's stage, off unless a preset sets it): per sample, with probability p, one random rectangle set to
zero, drawn as torchvision's RandomErasing draws it (its scale and ratio defaults).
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


@dataclass(frozen=True)
class ScanAugmentConfig:
    point_dropout: float = 0.0  # a scan keeps a share of its points drawn uniformly from [1 - point_dropout, 1]
    intensity_scale: float = 0.0  # intensities times a factor drawn uniformly from [1 - s, 1 + s], per scan

    def __post_init__(self) -> None:
        if not 0.0 <= self.point_dropout < 1.0:
            raise ValueError(f"point_dropout must be in [0, 1), got {self.point_dropout}")
        if not 0.0 <= self.intensity_scale < 1.0:
            raise ValueError(f"intensity_scale must be in [0, 1), got {self.intensity_scale}")


@dataclass(frozen=True)
class CutoutConfig:
    p: float = 0.0  # the probability that a sample gets a cut-out (0: off)
    scale: tuple[float, float] = (0.02, 0.33)  # the rectangle's share of the image area (torchvision's default)
    ratio: tuple[float, float] = (0.3, 3.3)  # its height / width (torchvision's default)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"cutout.p must be in [0, 1], got {self.p}")
        if not 0.0 < self.scale[0] <= self.scale[1] <= 1.0:
            raise ValueError(f"cutout.scale must be 0 < low <= high <= 1, got {list(self.scale)}")
        if not 0.0 < self.ratio[0] <= self.ratio[1]:
            raise ValueError(f"cutout.ratio must be 0 < low <= high, got {list(self.ratio)}")


def _uniform(g: torch.Generator, low: float, high: float, n: int | None = None) -> torch.Tensor:
    shape = () if n is None else (n,)
    return torch.empty(shape).uniform_(low, high, generator=g)


def _grayscale(images: torch.Tensor) -> torch.Tensor:
    r, g, b = images.unbind(-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def _rgb_to_hsv(images: torch.Tensor) -> torch.Tensor:
    r, g, b = images.unbind(-3)
    maxc, _ = images.max(dim=-3)
    minc, _ = images.min(dim=-3)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    safe = delta.clamp_min(1e-12)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, maxc], dim=-3)


def _hsv_to_rgb(images: torch.Tensor) -> torch.Tensor:
    """Branch-free: channel n in (5, 3, 1) for (r, g, b) is v - v s clamp(min(k, 4 - k), 0, 1), k = (n + 6h) mod 6."""
    h, s, v = images.unbind(-3)
    n = torch.tensor([5.0, 3.0, 1.0], dtype=images.dtype).view(3, 1, 1)
    if images.dim() == 4:
        n = n.unsqueeze(0)
    k = (n + 6.0 * h.unsqueeze(-3)) % 6.0
    return v.unsqueeze(-3) - (v * s).unsqueeze(-3) * torch.minimum(k, 4.0 - k).clamp(0.0, 1.0)


def color_jitter(images: torch.Tensor, cfg: ImageAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """B x 3 x H x W float in [0, 1]; per-image factors drawn as torchvision's ColorJitter, the four operations in
    one random order per batch (torchvision draws the order per image; batching them is what makes this cheap)."""
    b = images.size(0)

    def factor(strength: float) -> torch.Tensor:
        return _uniform(g, 1 - strength, 1 + strength, b).view(b, 1, 1, 1)

    for op in torch.randperm(4, generator=g).tolist():
        if op == 0 and cfg.brightness > 0:
            images = images * factor(cfg.brightness)
        elif op == 1 and cfg.contrast > 0:
            mean = _grayscale(images).mean(dim=(1, 2, 3), keepdim=True)
            images = (images - mean) * factor(cfg.contrast) + mean
        elif op == 2 and cfg.saturation > 0:
            gray = _grayscale(images)
            images = (images - gray) * factor(cfg.saturation) + gray
        elif op == 3 and cfg.hue > 0:
            hsv = _rgb_to_hsv(images.clamp(0, 1))
            hue = (hsv[:, 0] + _uniform(g, -cfg.hue, cfg.hue, b).view(b, 1, 1)) % 1.0
            images = _hsv_to_rgb(torch.cat([hue.unsqueeze(1), hsv[:, 1:]], dim=1))
        images = images.clamp(0, 1)
    return images


def random_affine(images: torch.Tensor, cfg: ImageAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """B x 3 x H x W: per image a rotation about the centre and a translation (fractions of the size);
    uncovered pixels become black."""
    b, _, h, w = images.shape
    angle = torch.deg2rad(_uniform(g, -cfg.rotation_deg, cfg.rotation_deg, b))
    tx = _uniform(g, -cfg.translate, cfg.translate, b) * 2  # affine_grid works in [-1, 1] normalised coordinates
    ty = _uniform(g, -cfg.translate, cfg.translate, b) * 2
    cos, sin = torch.cos(angle), torch.sin(angle)
    # Inverse map (output -> input) in normalised coordinates, with the aspect ratio taken into account.
    theta = torch.stack(
        [torch.stack([cos, sin * h / w, -tx], dim=1), torch.stack([-sin * w / h, cos, -ty], dim=1)], dim=1
    ).to(images.dtype)
    grid = F.affine_grid(theta, [b, 3, h, w], align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def augment_images(images: torch.Tensor, cfg: ImageAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """A batch B x 3 x H x W in [0, 1]: colour jitter, then the random affine transform."""
    return random_affine(color_jitter(images, cfg, g), cfg, g)


def _rotation(yaw: float, pitch: float, roll: float) -> torch.Tensor:
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = torch.tensor([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def random_rigid(points: torch.Tensor, cfg: CloudAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """N x C points (x, y, z first): a random rotation about the LiDAR origin and a random translation."""
    pr = math.radians(cfg.pitch_roll_deg)
    yaw, pitch, roll = (float(_uniform(g, -a, a)) for a in (math.radians(cfg.yaw_deg), pr, pr))
    rot = _rotation(yaw, pitch, roll).to(points.dtype)
    shift = torch.empty(3).uniform_(-cfg.translation_m, cfg.translation_m, generator=g).to(points.dtype)
    out = points.clone()
    out[:, :3] = points[:, :3] @ rot.T + shift
    return out


def joint_mirror(image: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror a place: the image flipped left-right and the cloud's y axis negated (LiDAR y points left)."""
    mirrored = points.clone()
    mirrored[:, 1] = -points[:, 1]
    return image.flip(-1), mirrored


def augment_scan(points: torch.Tensor, cfg: ScanAugmentConfig, g: torch.Generator) -> torch.Tensor:
    """N x 4 points (x, y, z, intensity): a random subset of them, their intensities scaled; positions untouched."""
    out = points
    if cfg.point_dropout > 0:
        keep = float(_uniform(g, 1.0 - cfg.point_dropout, 1.0))
        out = out[torch.rand(len(out), generator=g) < keep]
    if cfg.intensity_scale > 0:
        out = out.clone()
        out[:, 3] *= float(_uniform(g, 1.0 - cfg.intensity_scale, 1.0 + cfg.intensity_scale))
    return out


def random_cutout(images: torch.Tensor, cfg: CutoutConfig, g: torch.Generator) -> torch.Tensor:
    """B x C x H x W: each image, with probability cfg.p, gets one rectangle set to zero. As torchvision's
    RandomErasing: the area a share of H x W drawn from `scale`, the aspect ratio log-uniform in `ratio`, up to 10
    draws until the rectangle fits, none when no draw does."""
    if cfg.p == 0:
        return images
    out = images.clone()
    _, _, h, w = images.shape
    log_ratio = (math.log(cfg.ratio[0]), math.log(cfg.ratio[1]))
    for k in range(len(images)):
        if float(torch.rand((), generator=g)) >= cfg.p:
            continue
        for _ in range(10):
            area = h * w * float(_uniform(g, *cfg.scale))
            aspect = math.exp(float(_uniform(g, *log_ratio)))
            eh, ew = round(math.sqrt(area * aspect)), round(math.sqrt(area / aspect))
            if 0 < eh < h and 0 < ew < w:
                top = int(torch.randint(0, h - eh + 1, (), generator=g))
                left = int(torch.randint(0, w - ew + 1, (), generator=g))
                out[k, :, top : top + eh, left : left + ew] = 0
                break
    return out
