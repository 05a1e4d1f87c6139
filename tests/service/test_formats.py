"""Every supported file format parses to the same array, and the format is found from the bytes, not the name."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from service.errors import BadInput, TooLarge, UnsupportedFormat
from service.formats import Limits, decode, detect
from tests.service.conftest import cloud_array
from tests.service.formats_util import las_bytes, npy_of, pcd_bytes, ply_bytes

LIMITS = Limits(max_points=10_000, max_image_pixels=1_000_000)
POINTS = cloud_array(7, n=50)

CLOUD_FILES = {
    "las": lambda: las_bytes(POINTS),
    "laz": lambda: las_bytes(POINTS, compress=True),
    "ply-ascii": lambda: ply_bytes(POINTS, "ascii"),
    "ply-binary-le": lambda: ply_bytes(POINTS, "binary_little_endian"),
    "ply-binary-be": lambda: ply_bytes(POINTS, "binary_big_endian"),
    "pcd-ascii": lambda: pcd_bytes(POINTS, "ascii"),
    "pcd-binary": lambda: pcd_bytes(POINTS, "binary"),
    "npy": lambda: npy_of(POINTS),
    "bin": lambda: POINTS.astype("<f4").tobytes(),  # headerless: 50 points, also 20-byte aligned (xyzir)
}


@pytest.mark.parametrize("kind", sorted(CLOUD_FILES))
def test_every_cloud_format_parses_to_the_same_points(kind: str) -> None:
    decoded = decode(CLOUD_FILES[kind](), LIMITS, name="upload.dat")  # a name that says nothing
    assert decoded.modality == "cloud"
    assert decoded.format == kind.split("-")[0].replace("laz", "las")
    assert decoded.layout == ("xyzi" if kind == "bin" else None)
    assert decoded.array.dtype == np.float64 and decoded.array.shape == (50, 4)
    assert decoded.array.flags.c_contiguous
    np.testing.assert_allclose(decoded.array[:, :3], POINTS[:, :3], atol=1e-3)  # LAS stores mm integers
    np.testing.assert_allclose(decoded.array[:, 3], POINTS[:, 3], atol=1e-4)
    # LAS: its scale; every other writer here stores float32 (ASCII: 6 decimals, finer than float32 at 40 m).
    float32_step = float(np.spacing(np.float32(np.abs(POINTS[:, :3]).max())))
    assert decoded.precision == (0.001 if kind in ("las", "laz") else float32_step)


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_images_decode_to_rgb(fmt: str) -> None:
    buffer = io.BytesIO()
    Image.new("L", (20, 10), color=128).save(buffer, format=fmt)  # greyscale: converted to RGB
    decoded = decode(buffer.getvalue(), LIMITS, name="cloud.bin")
    assert (decoded.modality, decoded.format, decoded.array.shape) == ("image", fmt.lower(), (10, 20, 3))
    assert (decoded.layout, decoded.precision) == (None, 0.0)


def test_npy_with_three_columns_is_accepted() -> None:
    decoded = decode(npy_of(POINTS[:, :3]), LIMITS)
    assert decoded.array.shape == (50, 3) and decoded.array.dtype == np.float64


def test_npy_keeps_float64_and_reports_its_precision() -> None:
    utm = POINTS.astype(np.float64) + np.array([635_000.0, 5_000_000.0, 0.0, 0.0])
    decoded = decode(npy_of(utm), LIMITS)
    np.testing.assert_array_equal(decoded.array, utm)  # not narrowed to float32
    assert decoded.precision == np.spacing(np.abs(utm[:, :3]).max()) < 1e-9
    assert decode(npy_of(utm.astype(np.float32)), LIMITS).precision == 0.5  # float32 at 5,000,000 m
    assert decode(npy_of(np.arange(12, dtype=np.int32).reshape(4, 3)), LIMITS).precision == 1.0


def test_random_bytes_are_unrecognised() -> None:
    noise = np.random.default_rng(0).integers(0, 256, size=1000, dtype=np.uint8).tobytes()
    with pytest.raises(UnsupportedFormat, match="unrecognised file format"):
        detect(noise + b"x")  # not a multiple of 12, 16 or 20 either
    with pytest.raises(UnsupportedFormat, match=r"upload\.dat: unrecognised file format \(1001 bytes\)"):
        decode(noise + b"x", LIMITS, name="upload.dat")
    assert detect(noise[:960]) == "bin"  # headerless and of a point length: decode reads the values


def test_random_bytes_of_kitti_length_are_refused() -> None:
    for seed in range(20):  # 1600 bytes: 16- and 20-byte aligned; some seeds read as all-finite float32
        noise = np.random.default_rng(seed).integers(0, 256, size=1600, dtype=np.uint8).tobytes()
        with pytest.raises(UnsupportedFormat, match="no float32 point layout reads as points"):
            decode(noise, LIMITS)


def test_lying_las_header_is_refused() -> None:
    data = bytearray(las_bytes(POINTS))
    data[107:111] = (5000).to_bytes(4, "little")  # legacy point count: 5000 announced, 50 present
    with pytest.raises(BadInput, match="LAS"):
        decode(bytes(data), LIMITS)


def test_truncated_las_is_refused() -> None:
    with pytest.raises(BadInput, match="LAS"):
        decode(las_bytes(POINTS)[:-100], LIMITS)


def test_truncated_laz_is_refused() -> None:
    with pytest.raises(BadInput, match="LAS"):
        decode(las_bytes(POINTS, compress=True)[:-200], LIMITS)


def test_truncated_ply_and_pcd_are_refused() -> None:
    with pytest.raises(BadInput, match="PLY"):
        decode(ply_bytes(POINTS, "binary_little_endian")[:-10], LIMITS)
    with pytest.raises(BadInput, match="PCD"):
        decode(pcd_bytes(POINTS, "binary")[:-10], LIMITS)


def test_npy_header_is_checked_before_reading() -> None:
    with pytest.raises(BadInput, match="NPY"):
        decode(npy_of(POINTS)[:-40], LIMITS)
    with pytest.raises(BadInput, match="N x 3 or N x 4"):
        decode(npy_of(np.zeros((4, 5), np.float32)), LIMITS)


def test_empty_and_non_finite_clouds_are_refused() -> None:
    with pytest.raises(BadInput, match="empty"):
        decode(npy_of(np.zeros((0, 3), np.float32)), LIMITS)
    bad = POINTS.copy()
    bad[3, 1] = np.nan
    with pytest.raises(BadInput, match="NaN"):
        decode(npy_of(bad), LIMITS)
    bad[3, 1] = np.inf
    with pytest.raises(BadInput, match="NaN or infinite"):
        decode(ply_bytes(bad, "binary_little_endian"), LIMITS)


def test_point_and_pixel_limits() -> None:
    with pytest.raises(TooLarge, match="VXP_MAX_POINTS"):
        decode(las_bytes(POINTS), Limits(max_points=10, max_image_pixels=100))
    buffer = io.BytesIO()
    Image.new("RGB", (20, 10)).save(buffer, format="PNG")
    with pytest.raises(TooLarge, match="VXP_MAX_IMAGE_PIXELS"):
        decode(buffer.getvalue(), Limits(max_points=10, max_image_pixels=100))


def test_truncated_image_is_refused() -> None:
    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(buffer, "JPEG")
    with pytest.raises(BadInput, match="could not be decoded"):
        decode(buffer.getvalue()[:200], LIMITS)


def test_empty_file_is_refused() -> None:
    with pytest.raises(BadInput, match="empty"):
        decode(b"", LIMITS)


def _png_header(width: int, height: int) -> bytes:
    """A PNG that announces width x height pixels and holds none (a decompression bomb's header)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


def test_image_bomb_headers_are_413_not_decoded() -> None:
    for limit in (10**6, 10**10):  # ours below PIL's own bomb limit, and above it
        with pytest.raises(TooLarge):
            decode(_png_header(20_000, 20_000), Limits(max_points=10, max_image_pixels=limit))


def test_negative_counts_are_refused() -> None:
    data = pcd_bytes(POINTS, "ascii").replace(b"POINTS 50", b"POINTS -5")
    with pytest.raises(BadInput, match="negative"):
        decode(data, LIMITS)
