"""Sensor profiles: how a rig's sensors differ from the one the encoders were trained on, applied before encoding.

A profile has three optional parts, all stored with a map (the rig its places come from) and all may be stated by a
request (a query from another vehicle); a request's part replaces the map's, a part given as null clears the map's
for that request, a part neither gives is the identity.

- `lidar_to_encoder`: the 4 x 4 rigid transform from this LiDAR's frame into the encoder's LiDAR frame (x forward,
  y left, z up: the frame of the manifest's `cloud_encoder.point_cloud_range` and `camera.lidar_to_camera`), applied
  to every point before the encoder crops its range. nuScenes LIDAR_TOP (x right, y forward, z up) is
  [[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]; its translation can also move the origin to the height
  of the training LiDAR above the road.
- `camera`: the query camera's pinhole intrinsics in pixels (`width`, `height`, `fx`, `fy`, `cx`, `cy`; OpenCV's
  convention, pixel centres at integer coordinates) of an undistorted image. Given, the image is resampled into
  the field of view of the training camera (the manifest's `camera`, normalised intrinsics) at the encoder's input
  size: each encoder pixel takes the query pixel that sees the same ray (the cameras' orientations are taken to be
  the same). Absent, the image is centre-cropped to the training camera's aspect ratio and then resized to the
  encoder's input as training resized its images (bilinear), so an image of the training camera's own size is
  encoded exactly as in training.
- `virtual_lidar`: the scan pattern of the LiDAR the model was trained with (`beams`, `top_deg`, `bottom_deg`: the
  vertical field of view of the evenly spaced beams, `azimuth_steps` a revolution), applied to georeferenced clouds
  only (cuts of tile maps, and queries given their sensor pose; service/georef.py): a merged map holds every point
  any pass saw, and the encoder, trained on single scans, needs what one LiDAR at the pose would have seen.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from PIL import Image

from common.manifest import Camera
from service.errors import BadInput

PARTS = ("lidar_to_encoder", "camera", "virtual_lidar")
CAMERA_FIELDS = ("width", "height", "fx", "fy", "cx", "cy")
VIRTUAL_LIDAR_FIELDS = ("beams", "top_deg", "bottom_deg", "azimuth_steps")
ORTHONORMAL_TOLERANCE = 1e-4
# The training view may be at most this much wider (padded black) or narrower (magnified) than a query image.
MIN_VIEW, MAX_VIEW = 0.05, 4.0


def check_profile(profile: dict[str, Any], where: str = "profile") -> dict[str, Any]:
    """The profile with its parts checked (finite numbers, a rigid transform, a positive camera); BadInput names
    the part and the problem. Parts are plain JSON values, as stored and shown; a part given as None stays None (a
    request's null, which merge reads as "not this part")."""
    unknown = [key for key in profile if key not in PARTS]
    if unknown:
        raise BadInput(f"{where} has unknown parts {unknown}; it may have {list(PARTS)}")
    checks = {"lidar_to_encoder": _check_transform, "camera": _check_camera, "virtual_lidar": _check_virtual_lidar}
    return {part: None if value is None else checks[part](value, f"{where}.{part}") for part, value in profile.items()}


def merge(base: dict[str, Any], override: dict[str, Any] | None) -> dict[str, Any]:
    """The map's profile with the parts a request states replacing its own; a part the request gives as None is
    dropped (a map's stored camera cleared for the request)."""
    return {part: value for part, value in {**base, **(override or {})}.items() if value is not None}


def camera_warnings(query: dict[str, Any], stored: dict[str, Any]) -> list[str]:
    """What an image query should be told when its profile and the map's differ on the camera: the map's places
    were fitted to the encoder one way (centre crop, or resampled through their camera) and the query the other,
    so the same image no longer finds itself."""
    if ("camera" in query) == ("camera" in stored):
        return []
    if "camera" in query:
        return [("the query's profile has a camera but the map's has none: its places were encoded as centre crops"
                 " and this image was resampled through the camera into the training camera's view; the two agree"
                 " only when the map's images come from the training camera (give the map the camera, or leave it"
                 " out of the query)")]
    return [("the map's profile has a camera but this query cleared it: its places were resampled through that"
             " camera and this image was encoded as a centre crop, so the same image does not find itself")]


def _check_transform(value: Any, where: str) -> list[list[float]]:
    try:
        matrix = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInput(f"{where} must be a 4 x 4 matrix of numbers") from None
    if matrix.shape != (4, 4):
        raise BadInput(f"{where} must be a 4 x 4 matrix, got shape {list(matrix.shape)}")
    if not np.isfinite(matrix).all():
        raise BadInput(f"{where} has NaN or infinite values")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise BadInput(f"{where}: the last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if error > ORTHONORMAL_TOLERANCE:
        raise BadInput(f"{where}: the rotation (upper-left 3 x 3) is not orthonormal"
                       f" (R^T R differs from I by {error:.3g})")
    if np.linalg.det(rotation) < 0:
        raise BadInput(f"{where}: the rotation is a reflection (determinant -1); frames must be right-handed")
    return matrix.tolist()


def _numbers(value: Any, fields: tuple[str, ...], where: str) -> dict[str, float]:
    """An object of exactly these finite numbers."""
    if not isinstance(value, dict):
        raise BadInput(f"{where} must be an object with {list(fields)}")
    missing = [key for key in fields if key not in value]
    unknown = [key for key in value if key not in fields]
    if missing or unknown:
        raise BadInput(f"{where} needs exactly {list(fields)}" + (f"; missing {missing}" if missing else "")
                       + (f"; unknown {unknown}" if unknown else ""))
    numbers: dict[str, float] = {}
    for key in fields:
        number = value[key]
        if isinstance(number, bool) or not isinstance(number, int | float) or not math.isfinite(number):
            raise BadInput(f"{where}.{key} must be a finite number, got {number!r}")
        numbers[key] = number
    return numbers


def _check_virtual_lidar(value: Any, where: str) -> dict[str, float]:
    lidar = _numbers(value, VIRTUAL_LIDAR_FIELDS, where)
    for key, low, high in (("beams", 1, 512), ("azimuth_steps", 8, 20_000)):
        if lidar[key] != int(lidar[key]) or not low <= lidar[key] <= high:
            raise BadInput(f"{where}.{key} must be a whole number from {low} to {high}, got {lidar[key]}")
        lidar[key] = int(lidar[key])
    if not -90 <= lidar["bottom_deg"] < lidar["top_deg"] <= 90:
        raise BadInput(f"{where}: need -90 <= bottom_deg < top_deg <= 90, got {lidar['bottom_deg']} and"
                       f" {lidar['top_deg']}")
    return lidar


def _check_camera(value: Any, where: str) -> dict[str, float]:
    camera = _numbers(value, CAMERA_FIELDS, where)
    for key in ("width", "height"):
        if camera[key] != int(camera[key]) or camera[key] < 1:
            raise BadInput(f"{where}.{key} must be a positive whole number of pixels, got {camera[key]}")
        camera[key] = int(camera[key])
    for key in ("fx", "fy"):
        if camera[key] <= 0:
            raise BadInput(f"{where}.{key} must be positive, got {camera[key]}")
    return camera


def to_encoder_frame(points: np.ndarray, profile: dict[str, Any]) -> np.ndarray:
    """N x 3|4 points (x, y, z[, intensity]) moved by the profile's `lidar_to_encoder` (the identity without one)."""
    transform = profile.get("lidar_to_encoder")
    if transform is None:
        return points
    matrix = np.asarray(transform, dtype=np.float64)
    moved = np.array(points, dtype=np.float64)
    moved[:, :3] = points[:, :3] @ matrix[:3, :3].T + matrix[:3, 3]
    return moved


def view_box(width: int, height: int, profile: dict[str, Any], camera: Camera
             ) -> tuple[float, float, float, float]:
    """The box of a width x height query image (continuous pixel coordinates, possibly beyond the image) that the
    training camera would see: through the profile's camera intrinsics, else the centred crop of the training
    aspect ratio."""
    intrinsics = profile.get("camera")
    if intrinsics is None:
        return _centre_crop(width, height, camera.image_width / camera.image_height)
    if (width, height) != (intrinsics["width"], intrinsics["height"]):
        raise BadInput(f"the image is {width} x {height} pixels; the profile's camera is"
                       f" {intrinsics['width']} x {intrinsics['height']}")
    box = _training_view(intrinsics, camera)
    ratio = (box[2] - box[0]) / width, (box[3] - box[1]) / height
    if not (MIN_VIEW <= ratio[0] <= MAX_VIEW and MIN_VIEW <= ratio[1] <= MAX_VIEW):
        raise BadInput(f"through the profile's camera the training camera sees {ratio[0]:.3g} x {ratio[1]:.3g}"
                       f" times this image (allowed {MIN_VIEW} to {MAX_VIEW}): check fx, fy (pixels)")
    return box


def decode_size(width: int, height: int, profile: dict[str, Any], camera: Camera, input_width: int,
                input_height: int) -> tuple[int, int]:
    """The smallest size a width x height image may be decoded at (formats.decode's `image_size`) for fit_image to
    still resize its view box down, never up, to the encoder's input_width x input_height."""
    box = view_box(width, height, profile, camera)
    scale = min(1.0, max(input_width / (box[2] - box[0]), input_height / (box[3] - box[1])))
    return math.ceil(width * scale), math.ceil(height * scale)


def fit_image(rgb: np.ndarray, profile: dict[str, Any], camera: Camera, width: int, height: int,
              source_size: tuple[int, int] | None = None, scale: float = 1.0) -> np.ndarray:
    """An H x W x 3 uint8 image as the encoder's height x width input: the part of the image the training camera
    would see (view_box), resized as training resized (bilinear, antialiased); parts outside the image are black.
    `source_size` and `scale`: the image's size in its file and the decoded array's pixels per file pixel, for an
    image decoded smaller than its file (formats.Decoded); the view box is that of the file's size, scaled."""
    box = view_box(*(source_size or (rgb.shape[1], rgb.shape[0])), profile, camera)
    box = tuple(v * scale for v in box) if scale != 1.0 else box
    if box == (0, 0, rgb.shape[1], rgb.shape[0]) and (rgb.shape[1], rgb.shape[0]) == (width, height):
        return rgb
    image, box = _padded(Image.fromarray(rgb), box)
    return np.asarray(image.resize((width, height), Image.Resampling.BILINEAR, box=box))


def _centre_crop(width: int, height: int, aspect: float) -> tuple[float, float, float, float]:
    """The largest centred box of the given width / height ratio (fractional pixels: no rounding shift)."""
    if width / height > aspect:
        kept = height * aspect
        return ((width - kept) / 2, 0, (width + kept) / 2, height)
    kept = width / aspect
    return (0, (height - kept) / 2, width, (height + kept) / 2)


def _training_view(intrinsics: dict[str, float], camera: Camera) -> tuple[float, float, float, float]:
    """The box of the query image (continuous coordinates, pixel i covering [i, i + 1)) that sees the training
    camera's field of view: the training image's edge at normalised coordinate a is the ray (a - cx) / fx, which
    the query camera images at fx_q * ray + cx_q + 0.5 (the 0.5: OpenCV's pixel centres are at integers)."""
    def edge(a: float, f: float, c: float, f_q: float, c_q: float) -> float:
        return f_q * (a - c) / f + c_q + 0.5

    return (edge(0, camera.fx, camera.cx, intrinsics["fx"], intrinsics["cx"]),
            edge(0, camera.fy, camera.cy, intrinsics["fy"], intrinsics["cy"]),
            edge(1, camera.fx, camera.cx, intrinsics["fx"], intrinsics["cx"]),
            edge(1, camera.fy, camera.cy, intrinsics["fy"], intrinsics["cy"]))


def _padded(image: Image.Image, box: tuple[float, float, float, float]) -> tuple[Image.Image, tuple[float, ...]]:
    """The image on a black canvas large enough to hold the box (PIL resizes only from inside the image), and the
    box in the canvas's coordinates; the image itself when the box is inside it already."""
    left, top = max(0, math.ceil(-box[0])), max(0, math.ceil(-box[1]))
    right, bottom = max(0, math.ceil(box[2] - image.width)), max(0, math.ceil(box[3] - image.height))
    if not (left or top or right or bottom):
        return image, box
    canvas = Image.new("RGB", (image.width + left + right, image.height + top + bottom))
    canvas.paste(image, (left, top))
    return canvas, (box[0] + left, box[1] + top, box[2] + left, box[3] + top)
