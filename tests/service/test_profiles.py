"""Sensor profiles: validated, stored with a map, shown by GET, and applied before encoding (service/profiles.py)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from common.manifest import Camera
from service.errors import BadInput
from service.profiles import check_profile, fit_image, to_encoder_frame
from tests.service.conftest import admin, cloud_array, npy_bytes

CAMERA = Camera(image_width=320, image_height=240, fx=0.6, fy=0.8, cx=0.5, cy=0.5,  # the test manifest's
                lidar_to_camera=tuple(tuple(float(i == j) for j in range(4)) for i in range(4)))
NUSCENES_LIDAR = [[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # LIDAR_TOP (x right, y forward) -> ours


def _rotation_z(angle: float, t: tuple[float, float, float] = (0, 0, 0)) -> list[list[float]]:
    c, s = np.cos(angle), np.sin(angle)
    return [[c, -s, 0, t[0]], [s, c, 0, t[1]], [0, 0, 1, t[2]], [0, 0, 0, 1]]


def _gradient(width: int, height: int) -> np.ndarray:
    """An image whose red channel is the column and green the row (as fractions of 255): shifts are visible."""
    u = np.linspace(0, 255, width)[None, :].repeat(height, 0)
    v = np.linspace(0, 255, height)[:, None].repeat(width, 1)
    return np.stack([u, v, np.full_like(u, 128)], axis=2).astype(np.uint8)


@pytest.mark.parametrize(("profile", "message"), [
    ({"lidar_to_encoder": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "4 x 4 matrix, got shape \\[3, 3\\]"),
    ({"lidar_to_encoder": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "not orthonormal"),
    ({"lidar_to_encoder": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]}, "reflection"),
    ({"lidar_to_encoder": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}, "last row"),
    ({"lidar_to_encoder": [[float("nan"), 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "NaN or infinite"),
    ({"camera": {"width": 100, "height": 50, "fx": -1, "fy": 1, "cx": 0, "cy": 0}}, "camera.fx must be positive"),
    ({"camera": {"width": 100, "height": 50, "fx": 1}}, "missing \\['fy', 'cx', 'cy'\\]"),
    ({"camera": {"width": 10.5, "height": 50, "fx": 1, "fy": 1, "cx": 0, "cy": 0}}, "whole number"),
    ({"lens": "fisheye"}, "unknown parts \\['lens'\\]"),
    ({"virtual_lidar": {"beams": 32, "top_deg": -30, "bottom_deg": 10, "azimuth_steps": 1024}}, "bottom_deg < top_deg"),
    ({"virtual_lidar": {"beams": 0.5, "top_deg": 10, "bottom_deg": -30, "azimuth_steps": 1024}}, "whole number"),
    ({"virtual_lidar": {"beams": 32, "top_deg": 10, "bottom_deg": -30}}, "missing \\['azimuth_steps'\\]"),
])
def test_a_bad_profile_is_refused_naming_the_problem(profile: dict, message: str) -> None:
    with pytest.raises(BadInput, match=message):
        check_profile(profile)


def test_the_extrinsic_moves_points_into_the_encoder_frame() -> None:
    points = np.array([[1.0, 2.0, 3.0, 0.5], [-4.0, 0.0, 1.0, 0.1]])
    moved = to_encoder_frame(points, check_profile({"lidar_to_encoder": _rotation_z(np.pi / 2, (0, 0, 1.5))}))
    np.testing.assert_allclose(moved, [[-2.0, 1.0, 4.5, 0.5], [0.0, -4.0, 2.5, 0.1]], atol=1e-12)
    assert to_encoder_frame(points, {}) is points


def test_an_image_of_the_training_size_is_resized_as_in_training() -> None:
    rgb = _gradient(320, 240)
    expected = np.asarray(Image.fromarray(rgb).resize((32, 24), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(fit_image(rgb, {}, CAMERA, 32, 24), expected)


def test_a_wide_image_is_centre_cropped_to_the_training_aspect() -> None:
    rgb = _gradient(1600, 900)
    cropped = rgb[:, 200:1400]  # 1200 x 900 is 4:3, the training camera's aspect
    expected = np.asarray(Image.fromarray(cropped).resize((32, 24), Image.Resampling.BILINEAR))
    np.testing.assert_allclose(fit_image(rgb, {}, CAMERA, 32, 24).astype(int), expected.astype(int), atol=1)
    squashed = np.asarray(Image.fromarray(rgb).resize((32, 24), Image.Resampling.BILINEAR))
    assert np.abs(squashed.astype(int) - expected.astype(int)).max() > 20  # what the service did before


def test_query_intrinsics_resample_into_the_training_view() -> None:
    # A query camera with the training camera's field of view at another resolution sees the same picture.
    rgb = _gradient(640, 480)
    same_view = {"camera": {"width": 640, "height": 480, "fx": 0.6 * 640, "fy": 0.8 * 480,
                            "cx": 0.5 * 640 - 0.5, "cy": 0.5 * 480 - 0.5}}
    expected = np.asarray(Image.fromarray(rgb).resize((32, 24), Image.Resampling.BILINEAR))
    fitted = fit_image(rgb, check_profile(same_view), CAMERA, 32, 24)
    np.testing.assert_allclose(fitted.astype(int), expected.astype(int), atol=1)
    # Half the focal length (a wider lens): the training view is the central half of the image, magnified.
    wide = {"camera": {**same_view["camera"], "fx": 0.3 * 640, "fy": 0.4 * 480}}
    centre = np.asarray(Image.fromarray(rgb[120:360, 160:480]).resize((32, 24), Image.Resampling.BILINEAR))
    np.testing.assert_allclose(fit_image(rgb, check_profile(wide), CAMERA, 32, 24).astype(int),
                               centre.astype(int), atol=2)
    # Twice the focal length (a narrower lens): the image fills the central half of the view, the rest is black.
    narrow = {"camera": {**same_view["camera"], "fx": 1.2 * 640, "fy": 1.6 * 480}}
    padded = fit_image(rgb, check_profile(narrow), CAMERA, 32, 24)
    assert padded[:5].max() == 0 and padded[:, :7].max() == 0 and padded[12, 16].max() > 0


def test_intrinsics_of_another_image_size_or_absurd_focal_length_are_refused() -> None:
    camera = {"width": 640, "height": 480, "fx": 384, "fy": 384, "cx": 319.5, "cy": 239.5}
    with pytest.raises(BadInput, match="the image is 320 x 240 pixels; the profile's camera is 640 x 480"):
        fit_image(_gradient(320, 240), check_profile({"camera": camera}), CAMERA, 32, 24)
    with pytest.raises(BadInput, match="check fx, fy"):
        fit_image(_gradient(640, 480), check_profile({"camera": {**camera, "fx": 1e6}}), CAMERA, 32, 24)


def _png(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()


def _npy(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points.astype(np.float32))
    return buffer.getvalue()


def test_a_map_stores_and_shows_its_profile_and_layout(client) -> None:
    body = {"name": "nusc", "modality": "cloud", "point_layout": "xyzir",
            "profile": {"lidar_to_encoder": NUSCENES_LIDAR}}
    created = client.post("/v1/maps", json=body, headers=admin())
    assert created.status_code == 201, created.text
    shown = client.get("/v1/maps/nusc").json()
    assert shown["point_layout"] == "xyzir"
    assert shown["profile"] == {"lidar_to_encoder": [[float(v) for v in row] for row in NUSCENES_LIDAR], "camera": None,
                                "virtual_lidar": None}
    plain = client.post("/v1/maps", json={"name": "plain", "modality": "image"}, headers=admin()).json()
    assert plain["point_layout"] == "auto"
    assert plain["profile"] == {"lidar_to_encoder": None, "camera": None, "virtual_lidar": None}


def test_a_map_with_a_bad_profile_is_a_422_naming_it(client) -> None:
    skew = [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    answer = client.post("/v1/maps", json={"name": "m", "modality": "cloud", "profile": {"lidar_to_encoder": skew}},
                         headers=admin())
    assert answer.status_code == 422
    assert "lidar_to_encoder" in answer.json()["error"] and "orthonormal" in answer.json()["error"]
    assert client.get("/v1/maps/m").status_code == 404


def test_a_cloud_from_another_rig_gives_the_training_rig_descriptor(client) -> None:
    ours = cloud_array(3)  # x forward, y left, z up
    theirs = ours.copy()
    theirs[:, 0], theirs[:, 1] = -ours[:, 1], ours[:, 0]  # x right, y forward
    reference = client.post("/v1/encode", files={"file": ("a.npy", _npy(ours))}).json()["descriptor"]
    raw = client.post("/v1/encode", files={"file": ("b.npy", _npy(theirs))}).json()["descriptor"]
    fixed = client.post("/v1/encode", files={"file": ("b.npy", _npy(theirs))},
                        data={"profile": json.dumps({"lidar_to_encoder": NUSCENES_LIDAR})}).json()["descriptor"]
    np.testing.assert_allclose(fixed, reference, atol=1e-5)
    assert np.abs(np.subtract(raw, reference)).max() > 1e-3
    # A map's profile is the default of its places and queries; a query may state another.
    client.post("/v1/maps", json={"name": "nusc", "modality": "cloud", "profile": {"lidar_to_encoder": NUSCENES_LIDAR}},
                headers=admin())
    added = client.post("/v1/maps/nusc/places", files={"file": ("b.npy", _npy(theirs))},
                        data={"northing": "1", "easting": "2"}, headers=admin())
    assert added.status_code == 201, added.text
    hit = client.post("/v1/maps/nusc/query", files={"file": ("a.npy", _npy(ours))},
                      data={"profile": json.dumps({"lidar_to_encoder": np.eye(4).tolist()})}).json()["results"][0]
    assert hit["distance"] == pytest.approx(0.0, abs=1e-4)


def test_an_image_query_with_intrinsics_and_a_bad_profile_field(client) -> None:
    rgb = _gradient(640, 480)
    camera = {"width": 640, "height": 480, "fx": 384.0, "fy": 384.0, "cx": 319.5, "cy": 239.5}
    ok = client.post("/v1/encode", files={"file": ("a.png", _png(rgb))},
                     data={"profile": json.dumps({"camera": camera})})
    assert ok.status_code == 200, ok.text
    for profile, message in [("{not json", "profile: Invalid JSON"),
                             ('{"camera": {"width": 640}}', "profile.camera.height"),
                             (json.dumps({"camera": {**camera, "width": 320}}), "the profile's camera is 320 x 480")]:
        answer = client.post("/v1/encode", files={"file": ("a.png", _png(rgb))}, data={"profile": profile})
        assert answer.status_code == 422, answer.text
        assert message in answer.json()["error"], answer.json()


def test_the_profile_is_part_of_a_places_identity(client) -> None:
    client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=admin())
    data = npy_bytes(5)
    first = client.post("/v1/maps/m/places", files={"file": ("a.npy", data)}, data={"northing": "0", "easting": "0"},
                        headers=admin())
    again = client.post("/v1/maps/m/places", files={"file": ("a.npy", data)}, data={"northing": "0", "easting": "0"},
                        headers=admin())
    moved = client.post("/v1/maps/m/places", files={"file": ("a.npy", data)},
                        data={"northing": "0", "easting": "0",
                              "profile": json.dumps({"lidar_to_encoder": _rotation_z(0.1)})}, headers=admin())
    assert (first.status_code, again.status_code, moved.status_code) == (201, 200, 201)
