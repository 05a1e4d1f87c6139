"""Georeferenced tiles: scans cut at a trajectory's poses equal the analytic world-to-LiDAR transform, across tiles
and formats (LAS 1.2, LAZ 1.4, float64 PLY, all written by real writers at UTM-like coordinates); every bad input
is a BadInput naming its tile, line or pose and the problem."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest

from service.encoders import load_manifest
from service.errors import BadInput, ServiceError
from service.formats import Limits, decode
from service.georef import (
    TileMap,
    cut_trajectory,
    decode_tile,
    georeferenced_message,
    inspect_georef_archive,
    load_georef_archive,
    move_to_sensor,
    parse_trajectory,
    plainly_georeferenced,
    to_sensor_frame,
)
from service.retrieval import Sensing, encoder_cloud
from service.store import Pose
from tests.service.formats_util import npy_of, ply_bytes
from tests.service.test_jobs import tar_archive, zip_archive

E0, N0 = 500_000.0, 5_000_000.0  # UTM-like: LAS offsets, and the tiles' south-west corner
RANGE = [0.0, -22.0, -4.0, 44.0, 22.0, 18.0]
POSE = Pose(northing=N0 + 50.0, easting=E0 + 95.0, height=101.8, yaw=0.0)  # range box over both tiles


def ground(e_lo: float, e_hi: float, seed: int, intensity: bool = True) -> np.ndarray:
    """Points on a 1 m grid over easting e_lo..e_hi, northing N0..N0+100, heights 100..103 m, on the 1 mm grid."""
    rng = np.random.default_rng(seed)
    e, n = np.meshgrid(np.arange(e_lo + 0.5, e_hi, 1.0), np.arange(N0 + 0.5, N0 + 100.0, 1.0), indexing="ij")
    z = np.round(100.0 + rng.uniform(0, 3, e.size), 3)
    columns = [e.ravel(), n.ravel(), z]
    if intensity:
        columns.append(rng.integers(0, 65536, e.size) / 65535.0)
    return np.column_stack(columns)


def las_bytes(points: np.ndarray, version: str = "1.2", compress: bool = False, scale: float = 0.001) -> bytes:
    import laspy

    las = laspy.create(point_format=3 if version == "1.2" else 6, file_version=version)
    las.header.scales = [scale] * 3
    las.header.offsets = [E0, N0, 0.0]
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    if points.shape[1] == 4:
        las.intensity = np.round(points[:, 3] * 65535).astype(np.uint16)
    buffer = io.BytesIO()
    las.write(buffer, do_compress=compress, laz_backend=laspy.LazBackend.Lazrs if compress else None)
    return buffer.getvalue()


def ply64_bytes(points: np.ndarray, tmp_path: Path) -> bytes:
    import open3d

    cloud = open3d.geometry.PointCloud()
    cloud.points = open3d.utility.Vector3dVector(points[:, :3])
    path = tmp_path / "tile.ply"
    assert open3d.io.write_point_cloud(str(path), cloud)
    data = path.read_bytes()
    assert b"property double x" in data  # float64 coordinates
    return data


def expected_cut(world: np.ndarray, pose: Pose, box: list[float]) -> np.ndarray:
    """The analytic transform, written out independently of the module."""
    d_east, d_north = world[:, 0] - pose.easting, world[:, 1] - pose.northing
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    local = np.column_stack([c * d_east + s * d_north, -s * d_east + c * d_north, world[:, 2] - pose.height,
                             world[:, 3:]])
    low, high = np.array(box[:3]), np.array(box[3:])
    return local[((local[:, :3] >= low) & (local[:, :3] < high)).all(axis=1)]


def sorted_rows(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(np.round(points, 3).T[::-1])]  # rounded keys: float noise must not reorder rows


def assert_same_points(actual: np.ndarray, expected: np.ndarray) -> None:
    assert actual.dtype == np.float32 and actual.shape == expected.shape
    np.testing.assert_allclose(sorted_rows(actual.astype(np.float64)), sorted_rows(expected), atol=2e-5)


@pytest.fixture(scope="module")
def two_tiles() -> tuple[np.ndarray, np.ndarray, TileMap]:
    """A LAS 1.2 tile (west) and a LAZ 1.4 tile (east), both with scale 0.001 and offsets E0, N0."""
    west, east = ground(E0, E0 + 100, seed=1), ground(E0 + 100, E0 + 200, seed=2)
    tiles = TileMap([("west.las", decode_tile(las_bytes(west, "1.2"), "west.las")),
                     ("east.laz", decode_tile(las_bytes(east, "1.4", compress=True), "east.laz"))])
    return west, east, tiles


def test_to_sensor_frame_is_the_documented_transform() -> None:
    # Facing north (yaw pi/2): 10 m north is 10 m ahead, 5 m east is 5 m to the right (y = -5), 2 m up is z = 2.
    world = np.array([[E0, N0 + 10, 7.0, 0.25], [E0 + 5, N0, 5.0, 0.5]])
    local = to_sensor_frame(world, N0, E0, 5.0, math.pi / 2)
    np.testing.assert_allclose(local, [[10, 0, 2, 0.25], [0, -5, 0, 0.5]], atol=1e-9)
    assert local.dtype == np.float64 and world[0, 0] == E0  # a copy


def test_a_point_ahead_along_yaw_lands_on_the_x_axis() -> None:
    yaw = 0.7
    pose = Pose(northing=N0 + 40.0, easting=E0 + 30.0, height=90.0, yaw=yaw)
    marker = np.array([[pose.easting + 10 * math.cos(yaw), pose.northing + 10 * math.sin(yaw), 90.5],
                       [pose.easting - 2 * math.sin(yaw), pose.northing + 2 * math.cos(yaw), 91.0],  # 2 m left
                       [pose.easting - 30, pose.northing - 30, 50.0], [pose.easting + 30, pose.northing + 30, 50.0]])
    data = las_bytes(np.round(marker, 3), "1.2")
    cut = TileMap([("marker.las", decode_tile(data, "marker.las"))]).cut(pose, [-5, -5, -5, 20, 20, 5])
    assert cut.shape == (2, 4)  # LAS has intensity (0 here)
    np.testing.assert_allclose(sorted_rows(cut.astype(np.float64)), [[0, 2, 1.0, 0], [10, 0, 0.5, 0]], atol=2e-3)


def test_a_cut_spanning_two_tiles_takes_points_of_both(two_tiles) -> None:
    west, east, tiles = two_tiles
    assert tiles.channels == 4 and len(tiles) == len(west) + len(east)
    cut = tiles.cut(POSE, RANGE)
    assert_same_points(cut, expected_cut(np.vstack([west, east]), POSE, RANGE))
    ahead = cut[:, 0] + POSE.easting  # yaw 0: x is easting
    assert (ahead < E0 + 100).sum() == 5 * 44 and (ahead > E0 + 100).sum() == 39 * 44  # 1 m grid, |y| < 22
    np.testing.assert_allclose(cut[:, 3], np.round(cut[:, 3] * 65535) / 65535, atol=1e-6)  # intensity kept


@pytest.mark.parametrize("yaw", [-2.5, 0.3, math.pi])
def test_a_rotated_cut_equals_the_analytic_transform(two_tiles, yaw: float) -> None:
    west, east, tiles = two_tiles
    pose = Pose(northing=N0 + 60.0, easting=E0 + 110.0, height=100.5, yaw=yaw, timestamp=1.0)
    assert_same_points(tiles.cut(pose, RANGE), expected_cut(np.vstack([west, east]), pose, RANGE))


def test_a_float64_ply_tile_next_to_a_las_tile_cuts_without_intensity(two_tiles, tmp_path: Path) -> None:
    west, east, _ = two_tiles
    tiles = TileMap([("west.las", decode_tile(las_bytes(west), "west.las")),
                     ("east.ply", decode_tile(ply64_bytes(east, tmp_path), "east.ply"))])
    assert tiles.channels == 3  # not every tile has intensity: dropped, never invented
    assert_same_points(tiles.cut(POSE, RANGE), expected_cut(np.vstack([west, east])[:, :3], POSE, RANGE))


def test_a_pose_outside_every_tile_is_refused_with_the_tiles_extent(two_tiles) -> None:
    _, _, tiles = two_tiles
    with pytest.raises(BadInput, match=r"trajectory\.csv line 7: the pose .* lies outside every tile") as err:
        tiles.cut(Pose(northing=N0 + 500, easting=E0 + 50, height=100, yaw=0), RANGE, where="trajectory.csv line 7")
    assert "easting 500000.500..500199.500, northing 5000000.500..5000099.500" in err.value.message


def test_a_cut_with_no_point_in_range_is_refused(two_tiles) -> None:
    _, _, tiles = two_tiles
    too_high = Pose(northing=N0 + 50, easting=E0 + 50, height=300.0, yaw=1.0)
    with pytest.raises(BadInput, match=r"pose: no tile point lies within the encoder's range .* is height the LiDAR"):
        tiles.cut(too_high, RANGE)
    corner = Pose(northing=N0 + 99.0, easting=E0 + 199.0, height=101.0, yaw=0.0)  # looking out of the map
    with pytest.raises(BadInput, match=r"no tile point lies within .*yaw 0.0000\)$"):
        tiles.cut(corner, [0.6, -0.1, -4, 44, 0.1, 18])


def test_a_float32_ply_at_utm_coordinates_is_refused_naming_its_precision() -> None:
    data = ply_bytes(ground(E0, E0 + 10, seed=3).astype(np.float32), "binary_little_endian")
    with pytest.raises(BadInput, match=r"tile a/b.ply: its coordinates are stored with a step of 0.5 m.*"
                                       r"as LAS/LAZ with a scale/offset .* or as float64 PLY"):
        TileMap([("a/b.ply", decode_tile(data, "a/b.ply"))])


def test_a_las_tile_with_a_coarse_scale_is_refused() -> None:
    data = las_bytes(ground(E0, E0 + 10, seed=4), scale=0.1)
    with pytest.raises(BadInput, match=r"tile coarse.las: its coordinates are stored with a step of 0.1 m"):
        TileMap([("coarse.las", decode_tile(data, "coarse.las"))])


def test_a_damaged_or_foreign_tile_is_an_error_naming_it() -> None:
    data = las_bytes(ground(E0, E0 + 10, seed=5))
    with pytest.raises(BadInput, match=r"^tile cut.las is not a valid LAS point cloud"):
        decode_tile(data[: len(data) // 2], "cut.las")
    with pytest.raises(BadInput, match=r"^tile photo.las is an image \(PNG\), not a point cloud"):
        decode_tile(b"\x89PNG\r\n\x1a\n" + bytes(64), "photo.las")
    with pytest.raises(BadInput, match=r"^tile empty\.las is empty"):
        decode_tile(b"", "empty.las")
    with pytest.raises(ServiceError, match=r"^tile junk.ply: unrecognised file format"):
        decode_tile(b"not a cloud", "junk.ply")
    with pytest.raises(BadInput, match="no tiles were given"):
        TileMap([])


def test_the_trajectory_csv_is_validated_line_by_line() -> None:
    rows = parse_trajectory('northing,easting,height,yaw,timestamp,tags\n'
                            '1,2,3,0.5,,\n4,5,6,-1,12.5,"{""run"": ""a""}"\n')
    assert [(r.line, r.pose, r.tags) for r in rows] == [
        (2, Pose(1.0, 2.0, 3.0, 0.5, None), {}), (3, Pose(4.0, 5.0, 6.0, -1.0, 12.5), {"run": "a"})]
    bad = {
        "northing,easting,height,yaw\n1,2,3,0\n1,2,3,abc\n": "trajectory.csv line 3: yaw 'abc' is not a number",
        "northing,easting,height,yaw\n1,2,,0\n": "trajectory.csv line 2: height is empty",
        "northing,easting,height,yaw\n1,2,3,nan\n": "trajectory.csv line 2: yaw must be a finite number",
        "northing,easting,height,yaw\n1,2,3,0,9\n": "trajectory.csv line 2: the row has more fields",
        "northing,easting,height,yaw,tags\n1,2,3,0,[1]\n": "trajectory.csv line 2: tags must be a JSON object",
        "northing,easting,height\n1,2,3\n": r"trajectory.csv lacks the columns \['yaw'\]",
        "northing,easting,height,yaw,roll\n1,2,3,0,0\n": r"trajectory.csv has unknown columns \['roll'\]",
        "northing,easting,height,yaw,yaw\n1,2,3,0,0\n": r"trajectory.csv has the columns \['yaw'\] more than once",
        "northing,easting,height,yaw\n": "trajectory.csv has no rows",
    }
    for text, message in bad.items():
        with pytest.raises(BadInput, match=message):
            parse_trajectory(text)


def tar_file(path: Path, members: dict[str, bytes]) -> Path:
    path.write_bytes(tar_archive(members, mode="w"))
    return path


TRAJECTORY = (f"northing,easting,height,yaw\n{N0 + 50},{E0 + 95},101.8,0\n{N0 + 900},{E0 + 95},101.8,0\n"
              f"{N0 + 30},{E0 + 150},101.0,1.5\n").encode()


@pytest.mark.parametrize("kind", ["tar", "zip"])
def test_an_archive_of_tiles_and_a_trajectory_yields_each_rows_cut_or_error(two_tiles, tmp_path: Path,
                                                                           kind: str) -> None:
    west, east, _ = two_tiles
    members = {"tiles/2024/west.LAS": las_bytes(west), "east.laz": las_bytes(east, "1.4", compress=True),
               "README.txt": b"ignored", "trajectory.csv": TRAJECTORY}
    if kind == "tar":
        path = tar_file(tmp_path / "tiles.tar", members)
    else:
        path = tmp_path / "tiles.zip"
        path.write_bytes(zip_archive(members))
    inspected = inspect_georef_archive(path, 100, 1 << 30)
    assert inspected.tiles == ("tiles/2024/west.LAS", "east.laz") and len(inspected.rows) == 3
    loaded, rows = load_georef_archive(path, 100, 1 << 30, max_tile_bytes=1 << 26)
    assert [t.name for t in loaded.tiles] == list(inspected.tiles) and rows == inspected.rows
    results = list(cut_trajectory(loaded, rows, RANGE))
    assert [row.line for row, _ in results] == [2, 3, 4]
    assert_same_points(results[0][1], expected_cut(np.vstack([west, east]), rows[0].pose, RANGE))
    assert isinstance(results[1][1], BadInput)
    assert results[1][1].message.startswith("trajectory.csv line 3: the pose (northing 5000900.000")
    assert_same_points(results[2][1], expected_cut(np.vstack([west, east]), rows[2].pose, RANGE))


def test_a_bad_archive_fails_as_a_whole_naming_the_tile_or_the_problem(tmp_path: Path) -> None:
    tile = las_bytes(ground(E0, E0 + 10, seed=6))
    cases = {
        "no_trajectory": ({"a.las": tile}, "the archive has no trajectory.csv at its root"),
        "no_tiles": ({"trajectory.csv": TRAJECTORY, "a.npy": b""}, r"the archive has no tiles \(\*.las, \*.laz"),
        "damaged": ({"trajectory.csv": TRAJECTORY, "ok.las": tile, "d/bad.laz": tile[:300]},
                    "^tile d/bad.laz is not a valid LAS point cloud"),
        "coarse": ({"trajectory.csv": TRAJECTORY, "f32.ply": ply_bytes(ground(E0, E0 + 5, 7).astype(np.float32),
                                                                       "binary_little_endian")},
                   "^tile f32.ply: its coordinates are stored with a step"),
        "bad_line": ({"trajectory.csv": b"northing,easting,height,yaw\n1,2,3,x\n", "a.las": tile},
                     "^trajectory.csv line 2: yaw 'x' is not a number"),
        "traversal": ({"trajectory.csv": TRAJECTORY, "../up.las": tile}, "escapes the archive"),
    }
    for name, (members, message) in cases.items():
        with pytest.raises(BadInput, match=message):
            load_georef_archive(tar_file(tmp_path / f"{name}.tar", members), 100, 1 << 30, 1 << 26)
    with pytest.raises(ServiceError, match=r"archive member 'ok\.las' is larger than 1000 bytes"):
        load_georef_archive(tmp_path / "damaged.tar", 100, 1 << 30, 1000)


def test_a_georeferenced_query_is_recognised_and_moved_by_its_origin_pose(artifacts: Path) -> None:
    manifest = load_manifest(artifacts)
    assert list(manifest.cloud_encoder.point_cloud_range) == RANGE
    limits = Limits(max_points=1_000_000, max_image_pixels=1)
    world = ground(E0, E0 + 100, seed=8)
    pose = Pose(northing=N0 + 50.0, easting=E0 + 40.0, height=101.0, yaw=0.4)
    scan = expected_cut(world, pose, RANGE)
    assert plainly_georeferenced(world, RANGE) and not plainly_georeferenced(scan, RANGE)
    decoded = decode(npy_of(world), limits, "q.npy")
    with pytest.raises(BadInput, match=r"q\.npy: the cloud's coordinates are georeferenced.*origin_northing"):
        encoder_cloud(decoded, manifest, Sensing(), "q.npy")
    assert "origin_easting, origin_height" in georeferenced_message("q.npy")
    expected = to_sensor_frame(world, 50 + N0, 40 + E0, 101, 0.4)[:, :3]
    for moved in (move_to_sensor(decoded, pose, RANGE), encoder_cloud(decoded, manifest, Sensing(origin=pose))):
        assert moved.dtype == np.float32 and len(moved) == len(world)
        np.testing.assert_allclose(moved[:, :3], expected, atol=2e-4)
    local = decode(npy_of(scan.astype(np.float32)), limits, "s.npy")
    np.testing.assert_array_equal(encoder_cloud(local, manifest, Sensing()), scan.astype(np.float32))
    with pytest.raises(BadInput, match=r"s\.npy: the pose .* lies outside the cloud.*LiDAR frame already"):
        move_to_sensor(local, pose, RANGE, "s.npy")
    with pytest.raises(BadInput, match="needs all of origin_northing"):
        move_to_sensor(decoded, Pose(northing=N0, easting=E0), RANGE, "q.npy")
    f32 = decode(npy_of(world.astype(np.float32)), limits, "f.npy")
    with pytest.raises(BadInput, match=r"f\.npy: its coordinates are stored with a step of 0\.5 m"):
        move_to_sensor(f32, pose, RANGE, "f.npy")


def test_the_virtual_lidar_keeps_the_nearest_point_per_beam_and_azimuth_step() -> None:
    from service.georef import visible

    lidar = {"beams": 3, "top_deg": 10.0, "bottom_deg": -10.0, "azimuth_steps": 360}
    ahead = np.array([[10.0, 0.0, 0.0, 0.1], [20.0, 0.0, 0.0, 0.2],  # the same ray: the farther one is hidden
                      [10.0, 0.0, 10 * math.tan(math.radians(10)), 0.3],  # the top beam
                      [10.0, 0.0, 10 * math.tan(math.radians(30)), 0.4],  # above the field of view
                      [0.0, 10.0, 0.0, 0.5], [0.0, 10.0, 0.5, 0.6]])  # to the left: 0 and 2.9 degrees up, one beam
    kept = visible(ahead, lidar)
    np.testing.assert_array_equal(kept[:, 3], [0.1, 0.3, 0.5])
    assert visible(ahead, None) is ahead


def test_a_cut_through_a_virtual_lidar_hides_what_the_pose_cannot_see(two_tiles) -> None:
    _, _, tiles = two_tiles
    lidar = {"beams": 32, "top_deg": 10.67, "bottom_deg": -30.67, "azimuth_steps": 1024}
    everything = tiles.cut(POSE, RANGE)
    seen = tiles.cut(POSE, RANGE, lidar=lidar)
    assert 0 < len(seen) < len(everything)
    kept = {tuple(row) for row in np.round(seen, 4).tolist()}
    assert kept <= {tuple(row) for row in np.round(everything, 4).tolist()}  # a subset of the cut, not new points
