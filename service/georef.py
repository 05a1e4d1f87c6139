"""Georeferenced point-cloud maps: per-pose LiDAR scans cut out of georeferenced LAS/LAZ/PLY tiles.

Definitions (the contract of this module):

- Tiles are point clouds in one metric projected CRS (e.g. a UTM zone): x = easting, y = northing, z = height, in
  metres. They are read through `service.formats.decode`, which honours LAS scale and offset (laspy applies them)
  and returns float64 [N, 3|4] (x, y, z[, intensity]) in the file's own coordinates, with `precision` = the file's
  worst-case coordinate step in metres. A tile whose step is coarser than `MAX_TILE_STEP` (0.02 m; a float32 PLY
  at UTM coordinates steps by 0.5 m or 1 m) is refused: store it as LAS/LAZ with a scale/offset, or as float64 PLY.
  All tiles are held in memory (millions of points are fine; maps larger than memory are not supported).
- Intensity is kept only when every tile has it; when any tile lacks it, every cut is x, y, z (intensity is
  dropped, never invented). The encoder ignores intensity today; the artifact contract allows [N, 4].
- A trajectory `trajectory.csv` has the columns `northing,easting,height,yaw[,timestamp][,tags]`, one place per
  row; `tags` is a JSON object of strings. Every problem names its line ("trajectory.csv line N: ..."); unknown,
  missing and repeated columns are refused.
- `yaw` is the heading of the LiDAR's x axis, counter-clockwise from grid east, in radians; `height` is the LiDAR
  origin's height in the tiles' vertical datum. The sensor frame is the encoder's LiDAR frame: x forward, y left,
  z up. A world point p = (E, N, Z) maps to sensor coordinates with d = p - (easting, northing, height):
      x = cos(yaw) dE + sin(yaw) dN,   y = -sin(yaw) dE + cos(yaw) dN,   z = dZ.
  Roll and pitch are taken as zero: right for a vehicle on level ground; mobile-mapping trajectories with large
  pitch or roll (ramps, hills, a tilted sensor) would need a full 6-DoF pose, which this module does not take.
- A cut is the tile points whose sensor coordinates lie inside the encoder's range box
  [x_min, y_min, z_min, x_max, y_max, z_max] (the artifact manifest's cloud_encoder.point_cloud_range), half-open
  like the encoder's own crop (min <= v < max), as float32 [M, 3|4] in the sensor frame.
- A query cloud is "plainly georeferenced" when the median |x| or the median |y| of its points is beyond
  max(GEOREFERENCED_MIN_M = 1000 m, GEOREFERENCED_FACTOR = 10 x the range's largest horizontal bound): a LiDAR scan
  in its own frame has most of its points within tens of metres, projected coordinates are 1e5..1e7 m. A cloud in
  a local map frame a few hundred metres from its origin is not caught; such a cloud needs its pose given too.

The points live in one float64 array sorted by a 2-D grid cell (`CELL_SIZE` m squares of easting x northing), so a
cut reads only the cells under its range box (one np.searchsorted slice per grid column).

Bulk archives for a service job: a tar or zip with tiles (*.las, *.laz, *.ply, any folder) and `trajectory.csv` at
its root; other members are ignored. The archive checks (listing limits, member names, links) are service.archives'.
A tile that cannot be read or decoded fails the whole job, since the cuts would silently lack its points; a row
whose pose falls outside the tiles or whose cut is empty fails alone.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.archives import list_members, parse_csv, parse_pose, parse_tags, read_members, read_text_member, utf8_text
from service.errors import BadInput, TooLarge
from service.formats import Decoded, Limits, decode, detect
from service.store import Pose, check_pose

MAX_TILE_STEP = 0.02  # metres: the coarsest coordinate step a tile may have
CELL_SIZE = 20.0  # metres: the grid index's cell side
MAX_TILE_POINTS = 200_000_000  # default points per tile file
TRAJECTORY_NAME = "trajectory.csv"
TRAJECTORY_COLUMNS = ("northing", "easting", "height", "yaw")  # required
TRAJECTORY_OPTIONAL = ("timestamp", "tags")
MAX_TRAJECTORY_BYTES = 64 << 20
TILE_SUFFIXES = (".las", ".laz", ".ply")
GEOREFERENCED_MIN_M = 1000.0
GEOREFERENCED_FACTOR = 10.0
ORIGIN_FIELDS = ("origin_northing", "origin_easting", "origin_height", "origin_yaw")

Range = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class TrajectoryRow:
    """One place of the trajectory: its line in the CSV, the LiDAR's pose (height and yaw always set), its tags."""

    line: int
    pose: Pose
    tags: dict[str, str]


@dataclass(frozen=True)
class Tile:
    """A loaded tile: its name, point count, coordinate step (m) and bounding box (E, N, Z minima then maxima)."""

    name: str
    points: int
    precision: float
    bounds: tuple[float, float, float, float, float, float]


# --- frames and ranges -----------------------------------------------------------------------------------------


def to_sensor_frame(points: np.ndarray, northing: float, easting: float, height: float, yaw: float) -> np.ndarray:
    """World points [N, 3|4] (E, N, Z[, intensity]) in the LiDAR frame of the pose: float64 [N, 3|4], x forward,
    y left, z up; columns past the third are copied unchanged. The one implementation for cuts and queries."""
    out = np.array(points, dtype=np.float64)  # a copy, float64 before subtracting large coordinates
    d_east = out[:, 0] - easting
    d_north = out[:, 1] - northing
    c, s = math.cos(yaw), math.sin(yaw)
    out[:, 0] = c * d_east + s * d_north
    out[:, 1] = -s * d_east + c * d_north
    out[:, 2] -= height
    return out


def to_world_frame(points: np.ndarray, northing: float, easting: float, height: float, yaw: float) -> np.ndarray:
    """The inverse of to_sensor_frame: LiDAR-frame points [N, 3|4] of the pose in the world (E, N, Z[, ...]),
    float64; E = easting + cos(yaw) x - sin(yaw) y, N = northing + sin(yaw) x + cos(yaw) y, Z = height + z."""
    out = np.array(points, dtype=np.float64)  # float64 before adding large coordinates
    x, y = out[:, 0].copy(), out[:, 1].copy()
    c, s = math.cos(yaw), math.sin(yaw)
    out[:, 0] = easting + c * x - s * y
    out[:, 1] = northing + s * x + c * y
    out[:, 2] += height
    return out


def visible(points: np.ndarray, lidar: dict[str, float] | None) -> np.ndarray:
    """What a LiDAR at the origin of `points` (sensor frame) would have returned: per beam (row of the vertical field
    of view, `beams` rows from top_deg to bottom_deg) and azimuth step, the nearest point; points outside the field
    of view are dropped. Every point when `lidar` is None. A cut or a merged map holds each pass's points, also
    those a single scan from the pose could not see, and far denser than one scan: the encoder was trained on
    scans (service/profiles.py, virtual_lidar)."""
    if lidar is None or len(points) == 0:
        return points
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    distance = np.linalg.norm(xyz, axis=1)
    elevation = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(distance, 1e-9), -1.0, 1.0)))
    spacing = (lidar["top_deg"] - lidar["bottom_deg"]) / max(lidar["beams"] - 1, 1)
    row = np.round((lidar["top_deg"] - elevation) / spacing).astype(np.int64)
    steps = int(lidar["azimuth_steps"])
    column = np.floor((np.arctan2(xyz[:, 1], xyz[:, 0]) + math.pi) / (2 * math.pi) * steps).astype(np.int64) % steps
    seen = (row >= 0) & (row < lidar["beams"]) & (distance > 0)
    cell = row * steps + column
    order = np.lexsort((distance, cell))  # by cell, nearest first
    first = np.r_[True, cell[order][1:] != cell[order][:-1]]
    nearest = order[first]
    return points[np.sort(nearest[seen[nearest]])]


def check_range(point_cloud_range: Sequence[float]) -> Range:
    """The encoder's range box as six floats [x_min, y_min, z_min, x_max, y_max, z_max], each min below its max."""
    values = tuple(float(v) for v in point_cloud_range)
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise BadInput(f"the point-cloud range must be six finite numbers, got {list(point_cloud_range)}")
    if not all(values[i] < values[i + 3] for i in range(3)):
        raise BadInput(f"the point-cloud range {list(values)} must have each minimum below its maximum")
    return values  # type: ignore[return-value]


def inside_range(points: np.ndarray, point_cloud_range: Range) -> np.ndarray:
    """Boolean mask of sensor-frame points inside the range box, half-open as the encoder crops."""
    low, high = np.asarray(point_cloud_range[:3]), np.asarray(point_cloud_range[3:])
    xyz = points[:, :3]
    return ((xyz >= low) & (xyz < high)).all(axis=1)


def _reach(point_cloud_range: Range) -> float:
    """The threshold of `plainly_georeferenced`, in metres."""
    horizontal = max(abs(point_cloud_range[i]) for i in (0, 1, 3, 4))
    return max(GEOREFERENCED_MIN_M, GEOREFERENCED_FACTOR * horizontal)


def plainly_georeferenced(points: np.ndarray, point_cloud_range: Sequence[float]) -> bool:
    """Whether a cloud's median |x| or median |y| lies beyond max(1000 m, 10 x the range's largest horizontal
    bound): coordinates of a map (e.g. UTM), not of a LiDAR frame."""
    if len(points) == 0:
        return False
    reach = _reach(check_range(point_cloud_range))
    medians = np.median(np.abs(np.asarray(points[:, :2], dtype=np.float64)), axis=0)
    return bool((medians > reach).any())


def georeferenced_message(name: str) -> str:
    """Why a plainly georeferenced query cloud is refused, and how to give its sensor pose."""
    return (
        f"{name}: the cloud's coordinates are georeferenced (map coordinates such as UTM, far outside the encoder's"
        " range in the LiDAR frame); give the sensor's pose with the form fields origin_northing, origin_easting,"
        " origin_height (the LiDAR's height in the cloud's vertical datum) and origin_yaw (heading of the LiDAR's"
        " x axis, counter-clockwise from grid east, radians) to have it moved into the LiDAR frame, or upload it in"
        " the LiDAR frame (x forward, y left, z up)"
    )


def move_to_sensor(decoded: Decoded, origin: Pose, point_cloud_range: Sequence[float], name: str = "file",
                   lidar: dict[str, float] | None = None) -> np.ndarray:
    """A georeferenced cloud moved into the LiDAR frame of the sensor at `origin`, float32 [N, 3|4]: the origin needs
    northing, easting, height and yaw, and the file a precision fit for map coordinates; with `lidar`, only what that
    LiDAR would have seen of the range box is kept (see TileMap.cut). Refused as a tile map's cut is (the same
    checks and messages, so a pose a job accepts is accepted here): the origin outside the cloud's extent (a cloud
    in the LiDAR frame already, most likely), or no point within the range or the virtual LiDAR's view."""
    box = check_range(point_cloud_range)
    check_pose(origin)
    if origin.height is None or origin.yaw is None:
        raise BadInput(f"{name}: a sensor pose needs all of {', '.join(ORIGIN_FIELDS)}")
    _check_precision(decoded.precision, name)
    points = decoded.array
    bounds = np.array([[*points[:, :3].min(axis=0), *points[:, :3].max(axis=0)]])
    _check_covered(bounds, origin, name, "the cloud", "the cloud spans",
                   f"; a cloud in the LiDAR frame already needs no pose: leave out {', '.join(ORIGIN_FIELDS)}")
    moved = to_sensor_frame(points, origin.northing, origin.easting, origin.height, origin.yaw)
    seen = _in_view(moved, inside_range(moved, box), origin, box, name, lidar, "cloud")
    return np.ascontiguousarray(moved if lidar is None else seen, dtype=np.float32)


def _check_covered(bounds: np.ndarray, pose: Pose, where: str, what: str, spans: str, hint: str = "") -> None:
    """BadInput unless (northing, easting) lies in one of the boxes [k, 6] (E, N, Z minima then maxima)."""
    b, north, east = bounds, pose.northing, pose.easting
    if ((b[:, 0] <= east) & (east <= b[:, 3]) & (b[:, 1] <= north) & (north <= b[:, 4])).any():
        return
    raise BadInput(
        f"{where}: the pose (northing {north:.3f}, easting {east:.3f}) lies outside {what}; {spans} easting"
        f" {b[:, 0].min():.3f}..{b[:, 3].max():.3f}, northing {b[:, 1].min():.3f}..{b[:, 4].max():.3f}{hint}"
    )


def _in_view(local: np.ndarray, inside: np.ndarray, pose: Pose, box: Range, where: str,
             lidar: dict[str, float] | None, what: str) -> np.ndarray:
    """The sensor-frame points inside the range box that the virtual LiDAR sees (all of them without one);
    BadInput, naming `where` and the pose, when none are left, saying which step emptied the cut."""
    at = (f"the pose (northing {pose.northing:.3f}, easting {pose.easting:.3f}, height {pose.height:.3f}, yaw"
          f" {pose.yaw:.4f})")
    if not inside.any():
        footprint = inside_range(np.column_stack([local[:, :2], np.full(len(local), box[2])]), box).sum()
        hint = (f"; {footprint} point(s) lie within its x, y bounds but none between z {box[2]:g} and {box[5]:g}:"
                f" is height the LiDAR's height in the {'tiles' if what == 'tile' else 'cloud'}' vertical datum?"
                if footprint else "")
        raise BadInput(f"{where}: no {what} point lies within the encoder's range {list(box)} (x forward, y left,"
                       f" z up, metres) of {at}{hint}")
    seen = visible(local[inside], lidar)
    if len(seen) == 0:
        assert lidar is not None
        raise BadInput(f"{where}: {int(inside.sum())} {what} point(s) lie within the encoder's range of {at}, but"
                       f" none within the virtual LiDAR's field of view ({lidar['top_deg']:g} to"
                       f" {lidar['bottom_deg']:g} degrees of elevation): check the pose's height or the profile's"
                       " virtual_lidar")
    return seen


def _check_precision(precision: float, name: str) -> None:
    if not precision <= MAX_TILE_STEP:  # NaN included
        raise BadInput(
            f"{name}: its coordinates are stored with a step of {precision:.3g} m, coarser than the {MAX_TILE_STEP} m"
            " a georeferenced cloud needs (float32 at UTM coordinates steps by 0.25 to 1 m); store it as LAS/LAZ with"
            " a scale/offset (e.g. 0.001 m), or as float64 PLY"
        )


# --- tiles -----------------------------------------------------------------------------------------------------


def is_tile_name(name: str) -> bool:
    """Whether a file or archive member is a tile by its name (*.las, *.laz, *.ply, any case)."""
    return name.lower().endswith(TILE_SUFFIXES)


def decode_tile(data: bytes, name: str, max_points: int = MAX_TILE_POINTS) -> Decoded:
    """A tile's bytes decoded as a point cloud (formats.decode); every error names the tile."""
    label = f"tile {name}"
    fmt = detect(data, label) if data else "empty"  # an unknown format: UnsupportedFormat naming the tile
    if fmt in ("jpeg", "png"):
        raise BadInput(f"{label} is an image ({fmt.upper()}), not a point cloud")
    return decode(data, Limits(max_points=max_points, max_image_pixels=1), label)


class TileMap:
    """Georeferenced tiles as one float64 array of points (E, N, Z[, intensity]) sorted by grid cell."""

    def __init__(self, tiles: Iterable[tuple[str, Decoded]], cell_size: float = CELL_SIZE,
                 max_points: int | None = None) -> None:
        """Index decoded tiles (name, Decoded); refuses images, empty input, tiles coarser than MAX_TILE_STEP and
        more than `max_points` points in all (TooLarge)."""
        arrays: list[np.ndarray] = []
        infos: list[Tile] = []
        total = 0
        for name, decoded in tiles:
            label = f"tile {name}"
            if decoded.modality != "cloud":
                raise BadInput(f"{label} is an image, not a point cloud")
            _check_precision(decoded.precision, label)
            points = np.asarray(decoded.array, dtype=np.float64)
            if points.ndim != 2 or points.shape[1] not in (3, 4) or len(points) == 0:
                raise BadInput(f"{label}: expected a non-empty N x 3|4 point cloud, got shape {list(points.shape)}")
            total += len(points)
            if max_points is not None and total > max_points:
                raise TooLarge(f"the tiles hold more than {max_points} points in all (up to {label})")
            low, high = points[:, :3].min(axis=0), points[:, :3].max(axis=0)
            infos.append(Tile(name, len(points), float(decoded.precision), (*map(float, low), *map(float, high))))
            arrays.append(points)
        if not arrays:
            raise BadInput("no tiles were given")
        names = [t.name for t in infos]
        if len(set(names)) != len(names):
            raise BadInput(f"tile {next(n for n in names if names.count(n) > 1)} is given twice")
        self.channels = 4 if all(a.shape[1] == 4 for a in arrays) else 3
        self.tiles: tuple[Tile, ...] = tuple(infos)
        self._bounds = np.array([t.bounds for t in infos])
        self.cell_size = float(cell_size)
        points = np.concatenate([a[:, : self.channels] for a in arrays])
        del arrays
        self._origin = points[:, :2].min(axis=0)
        cells_xy = self._cells_xy(points[:, 0], points[:, 1])
        self._shape = (int(cells_xy[0].max()) + 1, int(cells_xy[1].max()) + 1)  # columns (easting) x rows
        cells = cells_xy[0] * self._shape[1] + cells_xy[1]
        order = np.argsort(cells, kind="stable")
        self._cells = cells[order]
        self.points = points[order]  # float64 [N, channels], sorted by cell id

    def __len__(self) -> int:
        return len(self.points)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(easting min, northing min, easting max, northing max) of all tiles."""
        return (min(t.bounds[0] for t in self.tiles), min(t.bounds[1] for t in self.tiles),
                max(t.bounds[3] for t in self.tiles), max(t.bounds[4] for t in self.tiles))

    def _cells_xy(self, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.floor((east - self._origin[0]) / self.cell_size).astype(np.int64)
        iy = np.floor((north - self._origin[1]) / self.cell_size).astype(np.int64)
        return ix, iy

    def cut(self, pose: Pose, point_cloud_range: Sequence[float], where: str = "pose",
            lidar: dict[str, float] | None = None) -> np.ndarray:
        """The tile points inside the range box of the LiDAR at `pose` (height and yaw needed), in its frame, and
        (with `lidar`, a virtual_lidar profile part) only those that LiDAR would have seen: float32 [M, channels].
        The range box is convex and holds the sensor, so every point that hides one inside it is inside it too.
        BadInput, prefixed by `where`, when the pose lies outside every tile, no point lies within the range or the
        virtual LiDAR sees none of those."""
        box = check_range(point_cloud_range)
        try:
            check_pose(pose)
        except BadInput as err:
            raise BadInput(f"{where}: {err.message}") from None
        if pose.height is None or pose.yaw is None:
            raise BadInput(f"{where}: a cut needs the pose's height and yaw")
        _check_covered(self._bounds, pose, where, "every tile", f"the {len(self.tiles)} tile(s) span")
        candidates = self._candidates(pose, box)
        local = to_sensor_frame(candidates, pose.northing, pose.easting, pose.height, pose.yaw)
        return np.ascontiguousarray(_in_view(local, inside_range(local, box), pose, box, where, lidar, "tile"),
                                    dtype=np.float32)

    def _candidates(self, pose: Pose, box: Range) -> np.ndarray:
        """The points of the grid cells under the range box's footprint (a superset of the cut)."""
        c, s = math.cos(pose.yaw or 0.0), math.sin(pose.yaw or 0.0)
        xs, ys = np.array([box[0], box[0], box[3], box[3]]), np.array([box[1], box[4], box[1], box[4]])
        east = pose.easting + c * xs - s * ys
        north = pose.northing + s * xs + c * ys
        (ix0, ix1), (iy0, iy1) = (self._cells_xy(np.array([east.min(), east.max()]),
                                                 np.array([north.min(), north.max()])))
        ix0, ix1 = max(int(ix0), 0), min(int(ix1), self._shape[0] - 1)
        iy0, iy1 = max(int(iy0), 0), min(int(iy1), self._shape[1] - 1)
        if ix0 > ix1 or iy0 > iy1:
            return self.points[:0]
        columns = np.arange(ix0, ix1 + 1, dtype=np.int64) * self._shape[1]
        starts = np.searchsorted(self._cells, columns + iy0, side="left")
        ends = np.searchsorted(self._cells, columns + iy1, side="right")
        return np.concatenate([self.points[a:b] for a, b in zip(starts, ends)])


def cut_trajectory(tiles: TileMap, rows: Iterable[TrajectoryRow], point_cloud_range: Sequence[float],
                   name: str = TRAJECTORY_NAME, lidar: dict[str, float] | None = None,
                   ) -> Iterator[tuple[TrajectoryRow, np.ndarray | BadInput]]:
    """(row, cut float32 [M, channels] or the BadInput naming its line) for each row, in order: a row that fails
    does not stop the others. `lidar`: see TileMap.cut."""
    box = check_range(point_cloud_range)
    for row in rows:
        try:
            yield row, tiles.cut(row.pose, box, where=f"{name} line {row.line}", lidar=lidar)
        except BadInput as err:
            yield row, err


def scan_bytes(points: np.ndarray) -> bytes:
    """A cut as .npy bytes (float32 N x 3|4), what a bulk archive's scans/NNNNNN.npy holds and formats reads."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(points, dtype=np.float32), allow_pickle=False)
    return buffer.getvalue()


# --- trajectory ------------------------------------------------------------------------------------------------


def parse_trajectory(text: str, name: str = TRAJECTORY_NAME) -> list[TrajectoryRow]:
    """Rows of a trajectory CSV; every problem names `name` and its line (service.archives.parse_csv)."""
    return parse_csv(text, name, TRAJECTORY_COLUMNS, TRAJECTORY_OPTIONAL, _trajectory_row)


def _trajectory_row(raw: dict[str, str | None], where: str, line: int) -> TrajectoryRow:
    return TrajectoryRow(line, parse_pose(raw, where, TRAJECTORY_COLUMNS), parse_tags(raw.get("tags"), where))


def read_trajectory(path: Path) -> list[TrajectoryRow]:
    """A trajectory CSV file's rows; errors name the file."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise BadInput(f"{path}: cannot be read ({err.strerror or err})") from None
    return parse_trajectory(utf8_text(data, str(path)), str(path))


# --- bulk archives ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeorefArchive:
    """What a tiles-and-trajectory archive holds, as checked without decoding a tile."""

    tiles: tuple[str, ...]  # member names, in archive order
    rows: list[TrajectoryRow]


def inspect_georef_archive(path: Path, max_members: int, max_unpacked: int) -> GeorefArchive:
    """Validate the archive's listing (service.archives' limits and member checks), its trajectory.csv and that it
    has tiles; cheap enough for submission (no tile is decoded)."""
    members = list_members(path, max_members, max_unpacked)
    names = [m.name for m in members]
    if TRAJECTORY_NAME not in names:
        raise BadInput(f"the archive has no {TRAJECTORY_NAME} at its root")
    tiles = tuple(n for n in names if is_tile_name(n))
    if not tiles:
        raise BadInput(f"the archive has no tiles ({', '.join('*' + s for s in TILE_SUFFIXES)})")
    return GeorefArchive(tiles, parse_trajectory(read_text_member(path, TRAJECTORY_NAME, MAX_TRAJECTORY_BYTES)))


def load_georef_archive(path: Path, max_members: int, max_unpacked: int, max_tile_bytes: int,
                        limit: str = "the tile size limit", max_tile_points: int = MAX_TILE_POINTS,
                        max_points: int | None = None) -> tuple[TileMap, list[TrajectoryRow]]:
    """Inspect the archive, then read and decode every tile in one pass: the tile map and the trajectory rows.
    A tile that cannot be read (larger than max_tile_bytes: TooLarge naming `limit`) or decoded raises, naming it."""
    archive = inspect_georef_archive(path, max_members, max_unpacked)
    decoded = ((name, decode_tile(read(), name, max_tile_points))
               for name, read in read_members(path, set(archive.tiles), max_tile_bytes, limit))
    return TileMap(decoded, max_points=max_points), archive.rows
