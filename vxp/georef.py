"""`vxp georef TILE_OR_DIR... --trajectory CSV --out ARCHIVE.tar`: cut per-pose LiDAR scans out of georeferenced
LAS/LAZ/PLY tiles into a bulk archive that POST /v1/maps/{name}/places/bulk accepts.

The archive holds `places.csv` (file,northing,easting,height,yaw[,timestamp][,tags]) and one `scans/NNNNNN.npy`
(float32 N x 3|4 in the LiDAR frame: x forward, y left, z up) per trajectory row that could be cut, NNNNNN being the
row's index in the trajectory (from 0). The cut is the encoder's range box, read from an artifact folder's
manifest (--artifacts) or given (--range). Frames, yaw and the tiles' requirements: service/georef.py.

A folder argument is searched for *.las, *.laz and *.ply files (any depth); a file argument is read whatever its
name. A row that cannot be cut (pose outside the tiles, nothing within range) is reported on stderr with its line
and skipped; when every row fails nothing is written and the command fails.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import tarfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from tqdm import tqdm

from common.fsio import add_tar_member, atomic_file
from model.errors import VxpError
from service.encoders import load_manifest
from service.errors import ConfigError, ServiceError
from service.formats import Decoded
from service.georef import (
    TileMap,
    TrajectoryRow,
    check_range,
    cut_trajectory,
    decode_tile,
    is_tile_name,
    read_trajectory,
    scan_bytes,
)
from service.profiles import check_profile

TAR_MODES = {".tar": "w", ".tar.gz": "w:gz", ".tgz": "w:gz", ".tar.bz2": "w:bz2", ".tar.xz": "w:xz"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tiles", nargs="+", type=Path, metavar="TILE_OR_DIR",
                        help="georeferenced tiles (LAS/LAZ/PLY, x = easting, y = northing, z = height),"
                             " or folders of them")
    parser.add_argument("--trajectory", type=Path, required=True, metavar="CSV",
                        help="northing,easting,height,yaw[,timestamp][,tags]: the LiDAR's pose per place (yaw:"
                             " heading of its x axis, counter-clockwise from grid east, radians)")
    parser.add_argument("--out", type=Path, required=True, metavar="ARCHIVE.tar",
                        help="the bulk archive to write (.tar, .tar.gz, .tgz, .tar.bz2, .tar.xz)")
    box = parser.add_mutually_exclusive_group(required=True)
    box.add_argument("--artifacts", type=Path, metavar="DIR",
                     help="artifact folder whose manifest's cloud_encoder.point_cloud_range is the cut's box")
    box.add_argument("--range", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                     help="the cut's box in the LiDAR frame, metres (x_min y_min z_min x_max y_max z_max)")
    parser.add_argument("--virtual-lidar", type=float, nargs=4,
                        metavar=("BEAMS", "TOP_DEG", "BOTTOM_DEG", "AZIMUTH_STEPS"),
                        help="keep what the LiDAR the model was trained with would see from each pose (the nearest"
                             " point per beam and azimuth step), as a map's virtual_lidar profile does;"
                             " e.g. 32 10.67 -30.67 1024 for the synthetic town's (default: every point)")


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (ServiceError, ConfigError) as err:
        raise VxpError(getattr(err, "message", str(err))) from None


def _run(args: argparse.Namespace) -> int:
    mode = next((m for suffix, m in TAR_MODES.items() if args.out.name.endswith(suffix)), None)
    if mode is None:
        raise VxpError(f"--out {args.out}: the archive's name must end in one of {', '.join(TAR_MODES)}")
    if args.artifacts is not None:
        point_cloud_range = check_range(load_manifest(args.artifacts).cloud_encoder.point_cloud_range)
    else:
        point_cloud_range = check_range(args.range)
    lidar = None
    if args.virtual_lidar is not None:
        beams, top, bottom, steps = args.virtual_lidar
        lidar = check_profile({"virtual_lidar": {"beams": beams, "top_deg": top, "bottom_deg": bottom,
                                                 "azimuth_steps": steps}}, "--virtual-lidar")["virtual_lidar"]
    rows = read_trajectory(args.trajectory)
    tiles = load_tiles(tile_files(args.tiles))
    print(f"{len(tiles.tiles)} tile(s), {len(tiles)} points; cutting {len(rows)} scans in {list(point_cloud_range)}",
          file=sys.stderr)
    written, failed = write_archive(args.out, mode, tiles, rows, point_cloud_range, str(args.trajectory), lidar)
    print(f"wrote {args.out}: {written} scan(s)" + (f", {failed} row(s) failed (above)" if failed else ""))
    return 0


def tile_files(paths: list[Path]) -> list[Path]:
    """The tile files of the arguments: files as given, folders searched for *.las, *.laz, *.ply."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            inside = sorted(p for p in path.rglob("*") if p.is_file() and is_tile_name(p.name))
            if not inside:
                raise VxpError(f"{path}: the folder has no *.las, *.laz or *.ply tiles")
            found += inside
        elif path.is_file():
            found.append(path)
        else:
            raise VxpError(f"{path}: no such file or folder")
    return list(dict.fromkeys(found))


def load_tiles(files: list[Path]) -> TileMap:
    """The files decoded into one tile map (with a progress bar); the first bad tile ends it, naming the tile."""

    def decoded(bar: tqdm) -> Iterator[tuple[str, Decoded]]:
        for path in files:
            try:
                data = path.read_bytes()
            except OSError as err:
                raise VxpError(f"tile {path}: cannot be read ({err.strerror or err})") from None
            yield str(path), decode_tile(data, str(path))
            bar.update()

    with tqdm(total=len(files), desc="tiles", unit="tile", file=sys.stderr) as bar:  # closed before an error prints
        return TileMap(decoded(bar))


def write_archive(out: Path, mode: str, tiles: TileMap, rows: list[TrajectoryRow], point_cloud_range: Sequence[float],
                  trajectory_name: str, lidar: dict[str, float] | None = None) -> tuple[int, int]:
    """Write the cuts and places.csv to `out` atomically; (written, failed). VxpError, and `out` left as it was,
    when every row fails."""
    with_time = any(row.pose.timestamp is not None for row in rows)
    with_tags = any(row.tags for row in rows)
    header = ["file", "northing", "easting", "height", "yaw"] + ["timestamp"] * with_time + ["tags"] * with_tags
    manifest = io.StringIO()
    writer = csv.writer(manifest, lineterminator="\n")
    writer.writerow(header)
    written = failed = 0
    out.parent.mkdir(parents=True, exist_ok=True)
    with (atomic_file(out) as handle, tarfile.open(fileobj=handle, mode=mode) as tar,
          tqdm(total=len(rows), desc="scans", unit="scan", file=sys.stderr) as bar):
        for i, (row, cut) in enumerate(cut_trajectory(tiles, rows, point_cloud_range, trajectory_name, lidar)):
            bar.update()
            if isinstance(cut, ServiceError):
                tqdm.write(f"vxp georef: {cut.message}", file=sys.stderr)
                failed += 1
                continue
            name = f"scans/{i:06d}.npy"  # the row's index in the trajectory
            add_tar_member(tar, name, scan_bytes(cut))
            pose = row.pose
            fields = [name, repr(pose.northing), repr(pose.easting), repr(pose.height), repr(pose.yaw)]
            if with_time:
                fields.append("" if pose.timestamp is None else repr(pose.timestamp))
            if with_tags:
                fields.append(json.dumps(row.tags) if row.tags else "")
            writer.writerow(fields)
            written += 1
        if not written:  # leaves `out` as it was: atomic_file deletes its temporary file
            raise VxpError(f"every one of the {failed} trajectory row(s) failed (above); {out} was not written")
        add_tar_member(tar, "places.csv", manifest.getvalue().encode())
    return written, failed
