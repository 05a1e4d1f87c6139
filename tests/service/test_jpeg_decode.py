"""JPEG decoded at a reduced DCT scale for the encoder's input (formats.decode's image_size, profiles.decode_size):
the scale chosen, the view box carried over, and descriptors of the committed demo model that agree with the full
decode on real photos (the KITTI frames, as JPEG at their own size and at twice it)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from service.encoders import Encoders, check_artifacts
from service.errors import BadInput
from service.formats import Limits, decode
from service.profiles import check_profile, decode_size, fit_image
from tests.paths import KITTI_OBJECT

DEMO = KITTI_OBJECT.parents[2] / "demo" / "artifacts"
LIMITS = Limits(max_points=1000, max_image_pixels=50_000_000)
KITTI_FRAMES = sorted((KITTI_OBJECT / "image_2").glob("*.png"))


def _jpeg(rgb: np.ndarray, size: tuple[int, int] | None = None, quality: int = 90) -> bytes:
    image = Image.fromarray(rgb)
    if size is not None:
        image = image.resize(size, Image.Resampling.BICUBIC)
    out = io.BytesIO()
    image.save(out, "JPEG", quality=quality)
    return out.getvalue()


def _kitti_profile(frame: str, width: int, height: int, zoom: float = 1.0) -> dict:
    """The KITTI left colour camera (P2 of the frame's calibration) as a profile camera, for an image `zoom` x the
    frame's size."""
    p2 = next(line for line in (KITTI_OBJECT / "calib" / f"{frame}.txt").read_text().splitlines()
              if line.startswith("P2:"))
    p = np.array(p2.split()[1:], dtype=float).reshape(3, 4)
    return check_profile({"camera": {"width": width, "height": height, "fx": p[0, 0] * zoom, "fy": p[1, 1] * zoom,
                                     "cx": (p[0, 2] + 0.5) * zoom - 0.5, "cy": (p[1, 2] + 0.5) * zoom - 0.5}})


@pytest.fixture(scope="module")
def demo() -> Encoders:
    return Encoders(DEMO, threads=1)


def _descriptor(demo: Encoders, data: bytes, profile: dict, draft: bool) -> tuple[np.ndarray, float]:
    m = demo.manifest

    def image_size(width: int, height: int) -> tuple[int, int]:
        return decode_size(width, height, profile, m.camera, m.image_encoder.width, m.image_encoder.height)

    decoded = decode(data, LIMITS, "photo.jpg", image_size=image_size if draft else None)
    rgb = fit_image(decoded.array, profile, m.camera, m.image_encoder.width, m.image_encoder.height,
                    decoded.source_size, decoded.scale)
    return demo.encode_image(rgb)[0], decoded.scale


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_the_scale_is_the_smallest_that_still_fills_the_encoder_input() -> None:
    rgb = np.asarray(Image.open(KITTI_FRAMES[0]).convert("RGB"))
    camera = check_artifacts(DEMO).camera  # 4:3, the encoder's input 160 x 128
    for size, scale in (((1600, 900), 0.25), ((1242, 375), 0.5), ((400, 300), 0.5), ((300, 200), 1.0)):
        decoded = decode(_jpeg(rgb, size), LIMITS, "photo.jpg",
                         image_size=lambda w, h: decode_size(w, h, {}, camera, 160, 128))
        assert decoded.scale == scale and decoded.source_size == size, size
        height, width = decoded.array.shape[:2]  # its centred 4:3 crop is still no smaller than the input
        assert min(width, height * 4 / 3) >= 160 and min(height, width * 3 / 4) >= 128, size
    png = io.BytesIO()
    Image.fromarray(rgb).save(png, "PNG")
    decoded = decode(png.getvalue(), LIMITS, "frame.png", image_size=lambda w, h: (1, 1))  # PNG: always whole
    assert decoded.scale == 1.0 and decoded.array.shape == rgb.shape
    assert decoded.source_size == (rgb.shape[1], rgb.shape[0])


@pytest.mark.parametrize("frame", KITTI_FRAMES, ids=lambda p: p.stem)
def test_descriptors_of_the_reduced_decode_agree_with_the_full_decode(demo: Encoders, frame) -> None:
    rgb = np.asarray(Image.open(frame).convert("RGB"))
    height, width = rgb.shape[:2]
    for zoom in (1, 2):
        size = (width * zoom, height * zoom)
        data = _jpeg(rgb, size if zoom != 1 else None)
        for profile in ({}, _kitti_profile(frame.stem, *size, zoom)):
            fast, scale = _descriptor(demo, data, profile, draft=True)
            full, full_scale = _descriptor(demo, data, profile, draft=False)
            assert full_scale == 1.0 and scale < 1.0, (zoom, profile)
            assert _cosine(fast, full) >= 0.999, (frame.stem, zoom, profile, _cosine(fast, full))


def test_a_profile_camera_of_another_size_is_refused_before_decoding() -> None:
    rgb = np.asarray(Image.open(KITTI_FRAMES[0]).convert("RGB"))
    camera = check_artifacts(DEMO).camera
    profile = _kitti_profile("000000", 1000, 300)
    message = f"the image is {rgb.shape[1]} x {rgb.shape[0]} pixels; the profile's camera is 1000 x 300"
    with pytest.raises(BadInput, match=message):
        decode(_jpeg(rgb), LIMITS, "photo.jpg",
               image_size=lambda w, h: decode_size(w, h, profile, camera, 160, 128))


def test_the_service_decodes_jpeg_reduced_unless_told_not_to(make_client, tmp_path) -> None:
    rgb = np.asarray(Image.open(KITTI_FRAMES[1]).convert("RGB"))
    data = _jpeg(rgb, (1600, 900))
    descriptors = {}
    for setting in ("true", "false"):
        client = make_client(jpeg_draft=setting, store=str(tmp_path / setting))
        response = client.post("/v1/encode", files={"file": ("photo.jpg", data, "image/jpeg")})
        assert response.status_code == 200, response.text
        descriptors[setting] = np.array(response.json()["descriptor"])
    assert _cosine(descriptors["true"], descriptors["false"]) >= 0.99
    assert not np.array_equal(descriptors["true"], descriptors["false"])  # the two paths really differ


def test_a_bad_jpeg_draft_setting_is_a_configuration_error() -> None:
    from service.errors import ConfigError
    from service.settings import Settings

    env = {"VXP_ARTIFACTS": "a", "VXP_STORE": "s"}
    assert Settings.from_env({**env, "VXP_JPEG_DRAFT": "false"}).jpeg_draft is False
    assert Settings.from_env(env).jpeg_draft is True
    with pytest.raises(ConfigError, match="VXP_JPEG_DRAFT='maybe' is not a boolean"):
        Settings.from_env({**env, "VXP_JPEG_DRAFT": "maybe"})
