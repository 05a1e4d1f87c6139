"""Headerless point layouts (xyzi, xyzir, xyz; auto refuses rather than guesses), float64 coordinates and the
precision of files written by real writers (laspy, lazrs, open3d)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import get_args

import numpy as np
import pytest

from service.errors import BadInput, TooLarge, UnsupportedFormat
from service.formats import LAYOUTS, AmbiguousLayout, Layout, Limits, check_cloud, decode, detect

LIMITS = Limits(max_points=1_000_000, max_image_pixels=1_000_000)
KITTI = sorted((Path(__file__).parents[1] / "data" / "kitti_object" / "velodyne").glob("*.bin"))
UTM = np.array([500_000.0, 5_000_000.0, 0.0])


def kitti(index: int = 0, n: int | None = None) -> np.ndarray:
    """A real KITTI Velodyne scan, float32 [N, 4] (x, y, z, reflectance in [0, 1]), optionally its first n points."""
    return np.fromfile(KITTI[index], dtype="<f4").reshape(-1, 4)[:n]


def nuscenes_like(scan: np.ndarray) -> np.ndarray:
    """A nuScenes LIDAR_TOP-like float32 [N, 5] from a KITTI scan: x, y, z, intensity 0-255, ring 0..31."""
    elevation = np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1]))
    span = np.ptp(elevation) + 1e-9
    ring = np.clip(np.floor((elevation - elevation.min()) / span * 32), 0, 31)
    return np.column_stack([scan[:, :3], scan[:, 3] * 255, ring]).astype("<f4")


def test_layout_names() -> None:
    assert LAYOUTS == ("auto", "xyzi", "xyzir", "xyz") == get_args(Layout)
    with pytest.raises(BadInput, match=r"scan\.bin: unknown point layout 'xyzrgb'; expected one of auto, xyzi"):
        decode(kitti(0).tobytes(), LIMITS, "scan.bin", layout="xyzrgb")


# --- auto on real KITTI scans -----------------------------------------------------------------------------------


@pytest.mark.parametrize("index", range(3))
def test_real_kitti_scans_decode_as_xyzi(index: int) -> None:
    assert len(KITTI) == 3
    scan = kitti(index)
    decoded = decode(scan.tobytes(), LIMITS, "000000.bin")
    assert (decoded.modality, decoded.format, decoded.layout) == ("cloud", "bin", "xyzi")
    assert decoded.array.dtype == np.float64 and decoded.array.flags.c_contiguous
    np.testing.assert_array_equal(decoded.array, scan.astype(np.float64))
    assert decoded.precision == np.spacing(np.float32(np.abs(scan[:, :3]).max()))  # ~8e-6 m at 80 m
    assert detect(scan.tobytes()) == "bin"


@pytest.mark.parametrize(
    ("n", "also"),
    [
        (126_891, {"xyz"}),  # frame 000002 as it is: N = 3k, so the file is 12-byte aligned too
        (115_380, {"xyzir", "xyz"}),  # N = 15k: 16-, 20- and 12-byte aligned
        (115_375, {"xyzir"}),  # N = 5k
        (115_383, {"xyz"}),  # N = 3k
        (115_381, set()),
    ],
)
def test_kitti_scans_of_every_alignment_stay_xyzi(n: int, also: set[str]) -> None:
    scan = kitti(2 if n == 126_891 else 0, n)
    assert len(scan) == n
    data = scan.tobytes()
    assert {name for name, size in (("xyzir", 20), ("xyz", 12)) if len(data) % size == 0} == also
    decoded = decode(data, LIMITS)
    assert decoded.layout == "xyzi"
    np.testing.assert_array_equal(decoded.array, scan)


# --- auto on nuScenes-like scans: the issue -----------------------------------------------------------------------


@pytest.mark.parametrize("n", [115_384, 115_380, 115_381, 115_383])  # 16-aligned too; 16 and 12; alone; 12
def test_nuscenes_scan_is_xyzir_not_kitti(n: int) -> None:
    records = nuscenes_like(kitti(0, n))
    data = records.tobytes()
    decoded = decode(data, LIMITS, "n008-LIDAR_TOP.pcd.bin")
    assert (decoded.format, decoded.layout) == ("bin", "xyzir")
    np.testing.assert_array_equal(decoded.array, records[:, :4])  # x, y, z, intensity as stored; ring dropped
    assert decoded.array.shape == (n, 4) and decoded.array[:, 3].max() > 1  # nuScenes intensity is 0-255


def test_the_issue_file_no_longer_reads_as_kitti() -> None:
    data = nuscenes_like(kitti(0)).tobytes()
    assert len(data) % 16 == 0  # what made it pass as KITTI .bin before
    assert decode(data, LIMITS).layout == "xyzir"
    declared = decode(data, LIMITS, layout="xyzi")  # a declared layout is obeyed, even a wrong one
    assert declared.layout == "xyzi" and declared.array.shape == (len(data) // 16, 4)


# --- auto refuses rather than guesses -------------------------------------------------------------------------


def test_a_file_without_a_singling_signature_is_ambiguous() -> None:
    zeros = bytes(160)  # 16- and 20-byte aligned; every column 0: no column stands apart
    with pytest.raises(AmbiguousLayout) as caught:
        decode(zeros, LIMITS, "frame.bin")
    message = caught.value.message
    assert caught.value.status == 422 and isinstance(caught.value, BadInput) and "\n" not in message
    assert message.startswith("frame.bin: cannot tell the point layout of a headerless file of 160 bytes")
    assert "xyzi (16 bytes a point): 4th column in [0, 1] but x, y, z lie there too" in message
    assert "xyzir (20 bytes a point): ring column in [0, 255] but x, y, z are integers in [0, 255] too" in message
    assert "xyz (12" not in message  # 160 is not a multiple of 12
    assert message.endswith("declare it with the point_layout form field (xyzi, xyzir or xyz)"
                            " or the map's point_layout")
    with pytest.raises(BadInput, match=r"all 8 points lie at one location \(0, 0, 0\)"):  # declared: read, refused
        decode(zeros, LIMITS, layout="xyzir")


def test_normalised_xyz_is_ambiguous_with_xyzi() -> None:
    cloud = np.random.default_rng(0).uniform(0, 1, (40, 3)).astype("<f4")  # 480 bytes: 12, 16 and 20 aligned
    with pytest.raises(AmbiguousLayout, match=r"xyzi .*lie there too; xyzir .*not an integral ring index.*; "
                                              r"xyz .*no column signature"):
        decode(cloud.tobytes(), LIMITS)
    np.testing.assert_array_equal(decode(cloud.tobytes(), LIMITS, layout="xyz").array, cloud)


def test_a_lone_xyzi_candidate_with_intensity_out_of_range_is_refused() -> None:
    scan = kitti(0, 7).copy()  # 112 bytes: only xyzi fits by length
    scan[:, 3] = np.arange(7) * 9000.0  # raw uint16 intensity written as float: not [0, 1] nor [0, 255]
    with pytest.raises(AmbiguousLayout, match=r"xyzi \(16 bytes a point\): 4th column spans \[0, 5.4e\+04\]"):
        decode(scan.tobytes(), LIMITS, "raw.bin")
    assert decode(scan.tobytes(), LIMITS, layout="xyzi").array[6, 3] == 54_000.0


def test_georeferenced_float32_is_not_guessed() -> None:
    scan = (kitti(0, 7).astype(np.float64) + np.array([*UTM, 0.0])).astype("<f4")
    with pytest.raises(AmbiguousLayout, match=r"\|x\|, \|y\|, \|z\| reach 5e\+06, auto reads only below 1e\+05"):
        decode(scan.tobytes(), LIMITS)
    decoded = decode(scan.tobytes(), LIMITS, layout="xyzi")
    assert decoded.precision == 0.5  # float32 at northing 5,000,000 m: what a tile reader must refuse


def test_nan_bytes_are_not_a_point_file() -> None:
    scan = kitti(0, 7).copy()
    scan[3, 1] = np.nan
    with pytest.raises(UnsupportedFormat, match=r"xyzi \(16 bytes a point\): NaN or infinite values"):
        decode(scan.tobytes(), LIMITS)
    with pytest.raises(BadInput, match="NaN or infinite"):
        decode(scan.tobytes(), LIMITS, layout="xyzi")  # declared: still checked


def test_lengths_that_fit_no_layout_are_415_and_list_the_formats() -> None:
    with pytest.raises(UnsupportedFormat, match=r"scan\.bin: unrecognised file format \(1002 bytes\): expected JPEG"):
        decode(bytes(1002), LIMITS, "scan.bin")
    with pytest.raises(UnsupportedFormat, match="xyzi 16, xyzir 20 or xyz 12 bytes a point"):
        decode(bytes(1002), LIMITS)


def test_a_declared_layout_must_divide_the_length() -> None:
    data = kitti(0, 7).tobytes()  # 112 bytes
    with pytest.raises(BadInput, match=r"scan\.bin: 112 bytes is not a whole number of xyzir points \(20 bytes each\)"):
        decode(data, LIMITS, "scan.bin", layout="xyzir")
    with pytest.raises(BadInput, match="xyz points"):
        decode(data, LIMITS, layout="xyz")


def test_a_declared_layout_applies_to_headerless_files_only() -> None:
    from tests.service.formats_util import ply_bytes

    decoded = decode(ply_bytes(kitti(0, 10), "binary_little_endian"), LIMITS, layout="xyzir")
    assert (decoded.format, decoded.layout, decoded.array.shape) == ("ply", None, (10, 4))


def test_xyz_files() -> None:
    scan = kitti(0, 7)[:, :3].copy()  # 84 bytes: only xyz fits
    decoded = decode(scan.tobytes(), LIMITS)
    assert (decoded.layout, decoded.array.shape) == ("xyz", (7, 3))
    np.testing.assert_array_equal(decoded.array, scan)
    aligned = kitti(0, 1004)[:, :3].tobytes()  # 12048 bytes: xyzi fits by length too (its 4th column: y, z, x ...)
    with pytest.raises(AmbiguousLayout, match=r"xyzi \(16 bytes a point\): 4th column spans .*; xyz \(12 bytes"):
        decode(aligned, LIMITS)
    assert decode(aligned, LIMITS, layout="xyz").array.shape == (1004, 3)


def test_point_limit_applies_to_every_layout() -> None:
    data = kitti(0, 300).tobytes()  # 4800 bytes: xyzi 300, xyzir 240, xyz 400 points
    with pytest.raises(TooLarge, match=r"file \(BIN\): 240 points or more exceed the limit of 100 \(VXP_MAX_POINTS\)"):
        decode(data, Limits(max_points=100, max_image_pixels=1))
    with pytest.raises(TooLarge, match=r"300 points exceed the limit of 299"):
        decode(data, Limits(max_points=299, max_image_pixels=1))  # auto: xyzi, then its own count
    with pytest.raises(TooLarge, match=r"\(BIN xyz\): 400 points exceed the limit of 399"):
        decode(data, Limits(max_points=399, max_image_pixels=1), layout="xyz")


def test_check_cloud_returns_contiguous_float64() -> None:
    points = check_cloud(np.asfortranarray(kitti(0, 5)), 10, "x")
    assert points.dtype == np.float64 and points.flags.c_contiguous
    with pytest.raises(BadInput, match="N x 3 or N x 4"):
        check_cloud(nuscenes_like(kitti(0, 5)), 10, "x")


# --- real writers: LAS/LAZ (laspy, lazrs), PLY and PCD (open3d) ---------------------------------------------------


def utm_cloud(n: int = 500) -> np.ndarray:
    """float64 [N, 4]: a KITTI scan moved to UTM (easting 500,000 m, northing 5,000,000 m), intensity in [0, 1]."""
    scan = kitti(1, n).astype(np.float64)
    return np.column_stack([scan[:, :3] + UTM, scan[:, 3]])


def laspy_bytes(points: np.ndarray, point_format: int, version: str, compress: bool = False) -> bytes:
    import laspy

    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = UTM
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.round(points[:, 3] * 65535).astype(np.uint16)
    buffer = io.BytesIO()
    las.write(buffer, do_compress=compress, laz_backend=laspy.LazBackend.Lazrs if compress else None)
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("point_format", "version", "compress"),
    [(1, "1.2", False), (3, "1.2", False), (6, "1.4", False), (3, "1.2", True), (6, "1.4", True)],
)
def test_laspy_files_keep_utm_coordinates(point_format: int, version: str, compress: bool) -> None:
    points = utm_cloud()
    data = laspy_bytes(points, point_format, version, compress)
    assert data.startswith(b"LASF")
    decoded = decode(data, LIMITS, "tile.laz" if compress else "tile.las")
    assert (decoded.format, decoded.layout, decoded.array.dtype) == ("las", None, np.float64)
    assert decoded.precision == 0.001
    assert np.abs(decoded.array[:, :3] - points[:, :3]).max() <= 0.0005 + 1e-9  # within half the scale
    assert decoded.array[:, 0].min() > 499_900 and decoded.array[:, 1].min() > 4_999_900  # at UTM magnitude
    np.testing.assert_allclose(decoded.array[:, 3], points[:, 3], atol=1 / 65535)


def test_las_precision_is_the_largest_scale() -> None:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = np.array([0.01, 0.01, 0.001]), UTM
    las = laspy.LasData(header)
    las.x, las.y, las.z = [500_000.5], [5_000_000.25], [12.0]
    buffer = io.BytesIO()
    las.write(buffer)
    decoded = decode(buffer.getvalue(), LIMITS)
    assert decoded.precision == 0.01
    np.testing.assert_allclose(decoded.array[0, :3], [500_000.5, 5_000_000.25, 12.0], atol=1e-6)


def open3d_bytes(tmp_path: Path, points: np.ndarray, dtype: type, suffix: str, ascii: bool, intensity: bool) -> bytes:
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points[:, :3].astype(dtype)))
    if intensity:
        cloud.point["intensity"] = o3d.core.Tensor(points[:, 3:4].astype(dtype))
    path = tmp_path / f"cloud{suffix}"
    assert o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=ascii)
    return path.read_bytes()


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("intensity", [True, False])
def test_open3d_binary_files(tmp_path: Path, suffix: str, dtype: type, intensity: bool) -> None:
    points = utm_cloud()
    decoded = decode(open3d_bytes(tmp_path, points, dtype, suffix, False, intensity), LIMITS)
    assert decoded.format == suffix[1:] and decoded.array.dtype == np.float64
    assert decoded.array.shape == (len(points), 4 if intensity else 3)
    stored = points.astype(dtype).astype(np.float64)
    np.testing.assert_array_equal(decoded.array, stored if intensity else stored[:, :3])
    assert decoded.precision == np.spacing(dtype(np.abs(stored[:, :3]).max()))
    assert decoded.precision == (0.5 if dtype is np.float32 else 2.0**-30)  # northing ~5,000,000 m
    assert np.abs(decoded.array[:, :3] - points[:, :3]).max() <= decoded.precision / 2


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_open3d_ascii_files_report_the_digits_they_hold(tmp_path: Path, suffix: str, dtype: type) -> None:
    points = utm_cloud(50)
    decoded = decode(open3d_bytes(tmp_path, points, dtype, suffix, True, True), LIMITS)
    assert decoded.array.shape == (50, 4) and decoded.array.dtype == np.float64
    error = np.abs(decoded.array[:, :3] - points[:, :3]).max()
    assert error <= decoded.precision  # never worse than claimed (float32, then the digits: two roundings)
    # open3d writes 6 significant digits into an ASCII PLY (5e+06 for a northing): the precision says so; its
    # ASCII PCD has 10 (float32: then float32's 0.5 m at 5,000,000 m is the coarser).
    expected = {(".ply", np.float32): 10.0, (".ply", np.float64): 10.0, (".pcd", np.float32): 0.5}
    assert decoded.precision == expected.get((suffix, dtype), 0.001)


def test_cloudcompare_scalar_intensity_in_ply() -> None:
    points = kitti(0, 20)
    header = (
        b"ply\nformat binary_little_endian 1.0\ncomment Created by CloudCompare\nelement vertex 20\n"
        b"property float x\nproperty float y\nproperty float z\nproperty float scalar_Intensity\nend_header\n"
    )
    decoded = decode(header + points.tobytes(), LIMITS)
    np.testing.assert_array_equal(decoded.array, points)
    no_intensity = header.replace(b"scalar_Intensity", b"scalar_Distance")
    assert decode(no_intensity + points.tobytes(), LIMITS).array.shape == (20, 3)


def test_ascii_precision_is_the_step_of_the_digits_written() -> None:
    header = (b"ply\nformat ascii 1.0\nelement vertex 2\n"
              b"property double x\nproperty double y\nproperty double z\nend_header\n")
    truth = np.array([[500_000.1234, 5_000_000.5678, 12.25], [500_001.0, 5_000_022.0, 13.0]])
    for row_format, step in (("{:.3f}", 0.001), ("{:.6g}", 10.0), ("{:.10g}", 0.001), ("{:.0f}", 1.0)):
        text = "".join(" ".join(row_format.format(v) for v in row) + "\n" for row in truth).encode()
        decoded = decode(header + text, LIMITS)
        assert decoded.precision == pytest.approx(step, rel=1e-12), row_format
        assert np.abs(decoded.array - truth).max() <= step / 2 + 1e-9
    zeros = decode(header.replace(b"vertex 2", b"vertex 1") + b"0 0 0\n", LIMITS)
    assert zeros.precision == np.spacing(0.0) and zeros.array.shape == (1, 3)  # no digits: float64 at 0
