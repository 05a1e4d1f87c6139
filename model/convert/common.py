"""What every converter shares: checked access to the download, sampling by distance travelled, rigid
transforms, pinhole cameras (normalised calibration, resampling into a reference camera), test boxes around a
trajectory, and the closing step (write, validate, contact sheet, summary)."""

from __future__ import annotations

import shutil
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image
from scipy.spatial.transform import Rotation

from model.data.contact_sheet import write_contact_sheet
from model.data.format import Calibration, Header, PlaceDataset, Region, Sample, read_dataset, write_dataset
from model.data.geometry import in_test_regions
from model.errors import DatasetError

CONTACT_SHEET_NAME = "contact_sheet.png"


def require_dir(path: Path, expected: str) -> Path:
    """The folder, or a DatasetError saying which folder is missing and what it should hold."""
    if not path.is_dir():
        raise DatasetError(f"{path}: folder missing; expected {expected}")
    return path


def require_file(path: Path, expected: str) -> Path:
    if not path.is_file():
        raise DatasetError(f"{path}: file missing; expected {expected}")
    return path


def sample_by_distance(
    xy: np.ndarray, step_m: float, offset_m: float = 0.0, valid: np.ndarray | None = None
) -> np.ndarray:
    """Indices of the frames taken every `step_m` metres of path length, the first at `offset_m`.

    For each target distance offset + k * step the first usable frame (valid, at or past it) is taken, so a
    frame with missing files shifts its sample to the next frame instead of leaving a hole."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    usable = np.flatnonzero(np.ones(len(xy), bool) if valid is None else np.asarray(valid, bool))
    targets = np.arange(offset_m, travelled[-1] + 1e-9, step_m)
    pos = np.searchsorted(travelled[usable], targets - 1e-9, side="left")
    return np.unique(usable[pos[pos < len(usable)]])


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4 x 4 homogeneous transform from a 3 x 3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def se3_from_xyzrpy(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Pose from translation and Euler angles, R = Rz(yaw) Ry(pitch) Rx(roll) (the RobotCar SDK convention)."""
    return rigid(Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix(), [x, y, z])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to the xyz columns of an N x >=3 array (extra columns kept)."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[:, :3] = out[:, :3] @ T[:3, :3].T + T[:3, 3]
    return out


def pinhole_calibration(K: np.ndarray, width: int, height: int, lidar_to_camera: np.ndarray) -> Calibration:
    """The format's calibration of a pinhole camera: the 3 x 3 pixel matrix K normalised by the image size."""
    return Calibration(
        image_width=int(width),
        image_height=int(height),
        fx=float(K[0, 0] / width),
        fy=float(K[1, 1] / height),
        cx=float(K[0, 2] / width),
        cy=float(K[1, 2] / height),
        lidar_to_camera=tuple(tuple(float(v) for v in row) for row in np.asarray(lidar_to_camera)),
    )


def write_pinhole_image(source: Path, target: Path, own: Calibration, ref: Calibration) -> None:
    """Copy an undistorted image taken with the pinhole `own`, or resample it into the reference pinhole `ref`
    (both have the same axes, so a reference pixel maps to own pixel K_own K_ref^-1 (u, v, 1)). The image must
    have own's size; the written one has ref's (JPEG targets at quality 95)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    K_own = own.intrinsics_matrix(own.image_width, own.image_height)
    K_ref = ref.intrinsics_matrix(ref.image_width, ref.image_height)
    same_size = (own.image_width, own.image_height) == (ref.image_width, ref.image_height)
    with Image.open(source) as im:
        if im.size != (own.image_width, own.image_height):
            raise DatasetError(
                f"{source}: image of {im.size[0]}x{im.size[1]} pixels, its calibration is for "
                f"{own.image_width}x{own.image_height}"
            )
        if same_size and np.allclose(K_own, K_ref):
            shutil.copyfile(source, target)
            return
        A = K_own @ np.linalg.inv(K_ref)  # reference pixel -> own pixel
        out = im.convert("RGB").transform(
            (ref.image_width, ref.image_height), Image.Transform.AFFINE, tuple(A[:2].ravel()), Image.Resampling.BILINEAR
        )
    out.save(target, **({"quality": 95} if target.suffix.lower() in (".jpg", ".jpeg") else {}))


def read_region_boxes(
    path: Path, group_key: str, parse_group: Callable[[Any], str | None], half_size_m: float
) -> list[tuple[str | None, Region]]:
    """--regions FILE: a YAML list of {GROUP_KEY, name, northing, easting[, half_size_m]} square test boxes, as
    (group, box) pairs; `parse_group` turns an entry's group value (None when absent) into its group (a sequence,
    a location) or raises KeyError / TypeError / ValueError."""
    fields = f"{{{group_key}, name, northing, easting, half_size_m}}"
    try:
        entries = yaml.safe_load(require_file(path, "a YAML list of test-region boxes").read_text())
    except yaml.YAMLError as err:
        raise DatasetError(f"{path}: invalid YAML: {err}") from None
    if not isinstance(entries, list):
        raise DatasetError(f"{path}: expected a list of {fields}")
    regions = []
    for i, entry in enumerate(entries):
        try:
            group = parse_group(entry.get(group_key))
            n, e = float(entry["northing"]), float(entry["easting"])
            half = float(entry.get("half_size_m", half_size_m))
            name = str(entry.get("name", f"{group or 'region'}_{i + 1}"))
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise DatasetError(f"{path}: entry {i + 1}: expected {fields} with numbers ({err})") from None
        if half <= 0:
            raise DatasetError(f"{path}: entry {i + 1}: half_size_m must be positive, got {half}")
        regions.append((group, Region(name, n - half, n + half, e - half, e + half)))
    return regions


def enclosing_region(name: str, xy: np.ndarray, margin_m: float) -> Region:
    """The axis-aligned box around (northing, easting) positions, grown by `margin_m` on every side."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    return Region(name, float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


class Remap:
    """Bilinear resampling with a fixed map: output pixel (i, j) takes the source image at (rows[i, j],
    cols[i, j]); black outside the source. Neighbours and weights are computed once, so undistorting every
    image of a run costs four gathers per image."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, source_shape: tuple[int, int]):
        height, width = source_shape
        self.inside = ((rows >= 0) & (rows <= height - 1) & (cols >= 0) & (cols <= width - 1)).ravel()
        r0 = np.clip(np.floor(rows).astype(np.int64), 0, height - 2)
        c0 = np.clip(np.floor(cols).astype(np.int64), 0, width - 2)
        fr, fc = (rows - r0).ravel(), (cols - c0).ravel()
        flat = (r0 * width + c0).ravel()
        self.index = np.stack([flat, flat + 1, flat + width, flat + width + 1])
        self.weight = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc]).astype(np.float32)[
            ..., None
        ]
        self.source_shape, self.shape = source_shape, rows.shape

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.shape[:2] != self.source_shape:
            raise DatasetError(
                f"image of {image.shape[1]}x{image.shape[0]} pixels, the lens model is for "
                f"{self.source_shape[1]}x{self.source_shape[0]}"
            )
        pixels = image.reshape(-1, image.shape[2]).astype(np.float32)
        out = (pixels[self.index] * self.weight).sum(axis=0)
        out[~self.inside] = 0
        return np.clip(out, 0, 255).round().astype(np.uint8).reshape(*self.shape, image.shape[2])


def undistort_and_resize(
    distorted_at: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    raw_size: tuple[int, int],
    out_size: tuple[int, int],
) -> tuple[int, Remap]:
    """Undistortion and resizing in one resampling. `distorted_at(u, v)` gives, for undistorted full-size
    pixel coordinates, where they lie in the distorted image. The raw image is first box-reduced by the
    returned integer factor (the anti-aliasing a resize would do), then sampled once per output pixel."""
    (raw_w, raw_h), (out_w, out_h) = raw_size, out_size
    factor = max(1, min(raw_w // out_w, raw_h // out_h))
    v, u = np.mgrid[0:out_h, 0:out_w].astype(np.float64)
    ud, vd = distorted_at((u + 0.5) * raw_w / out_w - 0.5, (v + 0.5) * raw_h / out_h - 0.5)
    return factor, Remap((vd + 0.5) / factor - 0.5, (ud + 0.5) / factor - 0.5, (raw_h // factor, raw_w // factor))


@dataclass
class Summary:
    """What a conversion did, printed at the end: per run the samples, how many fall in the test regions,
    and every skipped frame with its reason."""

    dataset: str
    skipped: Counter = field(default_factory=Counter)  # (run, reason) -> frames

    def skip(self, run: str, reason: str, frames: int = 1) -> None:
        if frames:
            self.skipped[(run, reason)] += frames

    def text(self, header: Header, samples: list[Sample]) -> str:
        lines = [f"{self.dataset}: {len(samples)} samples in {len(header.runs)} runs"]
        for run in header.runs:
            run_samples = [s for s in samples if s.run == run]
            xy = np.array([[s.northing, s.easting] for s in run_samples]).reshape(-1, 2)
            inside = int(in_test_regions(xy, header.test_regions).sum())
            lines.append(f"  {run}: {len(run_samples)} samples, {inside} in test regions")
        for region in header.test_regions:
            xy = np.array([[s.northing, s.easting] for s in samples]).reshape(-1, 2)
            lines.append(f"  test region {region.name}: {int(region.contains(xy[:, 0], xy[:, 1]).sum())} samples")
        if self.skipped:
            lines.append("  skipped frames:")
            for (run, reason), n in sorted(self.skipped.items()):
                lines.append(f"    {run}: {n} ({reason})")
        else:
            lines.append("  skipped frames: none")
        return "\n".join(lines)


def finish(out_dir: Path, header: Header, samples: list[Sample], summary: Summary) -> PlaceDataset:
    """Write the header and CSVs, read the result back through the validating reader, draw the contact sheet
    and print the summary."""
    if not samples:
        raise DatasetError(f"{summary.dataset}: no sample could be made from the download (see the skipped frames)")
    write_dataset(out_dir, header, samples)
    dataset = read_dataset(out_dir)
    write_contact_sheet(dataset, Path(out_dir) / CONTACT_SHEET_NAME)
    print(summary.text(header, samples))
    print(f"  written to {out_dir} (contact sheet: {Path(out_dir) / CONTACT_SHEET_NAME})")
    return dataset
