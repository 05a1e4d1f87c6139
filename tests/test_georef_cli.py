"""`vxp georef`: tiles and a trajectory to a bulk archive that the service's bulk upload accepts, holding the cuts;
a row that cannot be cut is reported with its line and skipped; bad input is one line and exit status 2."""

from __future__ import annotations

import io
import os
import stat
import tarfile
from pathlib import Path

import numpy as np
import pytest

from service.archives import inspect_archive
from service.georef import TileMap, decode_tile
from service.store import Pose
from tests.service.test_georef import E0, N0, RANGE, ground, las_bytes, ply64_bytes
from vxp.cli import main

REPOSITORY = Path(__file__).resolve().parents[1]


@pytest.fixture
def tiles(tmp_path: Path) -> Path:
    folder = tmp_path / "tiles"
    (folder / "2024").mkdir(parents=True)
    (folder / "2024" / "west.las").write_bytes(las_bytes(ground(E0, E0 + 100, seed=1, intensity=False)))
    (folder / "east.ply").write_bytes(ply64_bytes(ground(E0 + 100, E0 + 200, seed=2), tmp_path))
    (folder / "notes.txt").write_text("not a tile")
    return folder


def trajectory(tmp_path: Path, rows: list[str], header: str = "northing,easting,height,yaw,timestamp,tags") -> Path:
    path = tmp_path / "trajectory.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def members(path: Path) -> dict[str, bytes]:
    with tarfile.open(path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar if m.isfile()}


def test_georef_writes_a_bulk_archive_of_the_cuts(tiles: Path, tmp_path: Path, capsys) -> None:
    csv = trajectory(tmp_path, [f"{N0 + 50},{E0 + 95},101.8,0.0,10.5,", f"{N0 + 900},{E0 + 95},101.8,0,11,",
                                f'{N0 + 30},{E0 + 150},101.0,1.5,,"{{""run"": ""day""}}"'])
    out = tmp_path / "out" / "scans.tar"
    assert main(["georef", str(tiles), "--trajectory", str(csv), "--out", str(out), "--artifacts",
                 str(REPOSITORY / "demo" / "artifacts")]) == 0
    captured = capsys.readouterr()
    assert f"{csv} line 3: the pose (northing 5000900.000, easting 500095.000) lies outside every tile" in captured.err
    assert "wrote" in captured.out and "2 scan(s), 1 row(s) failed" in captured.out

    rows = inspect_archive(out, 100, 1 << 30)  # what POST /v1/maps/{name}/places/bulk checks
    assert [(r.file, r.pose, r.tags) for r in rows] == [
        ("scans/000000.npy", Pose(N0 + 50, E0 + 95, 101.8, 0.0, 10.5), {}),
        ("scans/000002.npy", Pose(N0 + 30, E0 + 150, 101.0, 1.5, None), {"run": "day"})]
    reference = TileMap([(p.name, decode_tile(p.read_bytes(), p.name)) for p in sorted(tiles.rglob("*.*"))
                         if p.suffix != ".txt"])
    files = members(out)
    for row in rows:
        scan = np.load(io.BytesIO(files[row.file]))
        expected = reference.cut(row.pose, RANGE)  # the demo artifacts' range is RANGE
        assert scan.dtype == np.float32 and scan.shape == expected.shape and scan.shape[1] == 3  # PLY: no intensity
        np.testing.assert_array_equal(scan, expected)


def test_georef_takes_files_and_a_range(tiles: Path, tmp_path: Path) -> None:
    csv = trajectory(tmp_path, [f"{N0 + 50},{E0 + 50},101,0.5"], header="northing,easting,height,yaw")
    out = tmp_path / "one.tar.gz"
    assert main(["georef", str(tiles / "2024" / "west.las"), "--trajectory", str(csv), "--out", str(out),
                 "--range", "-10", "-10", "-5", "10", "10", "5"]) == 0
    assert [r.file for r in inspect_archive(out, 100, 1 << 30)] == ["scans/000000.npy"]
    assert members(out)["places.csv"].decode().splitlines()[0] == "file,northing,easting,height,yaw"
    scan = np.load(io.BytesIO(members(out)["scans/000000.npy"]))
    assert 360 < len(scan) < 440 and (np.abs(scan[:, :2]) <= 10).all()  # a 1 m grid in a 20 m square, rotated


def test_the_archive_has_the_mode_open_gives_a_file(tiles: Path, tmp_path: Path) -> None:
    """0666 less the umask, as `tar` or `cp` would write it (the atomic write's temporary file was 0600)."""
    csv = trajectory(tmp_path, [f"{N0 + 50},{E0 + 50},101,0.5"], header="northing,easting,height,yaw")
    out = tmp_path / "scans.tar"
    old = os.umask(0o022)
    try:
        assert main(["georef", str(tiles), "--trajectory", str(csv), "--out", str(out), "--range", "-10", "-10",
                     "-5", "10", "10", "5"]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644


@pytest.mark.parametrize("case, message", [
    ("missing_tile", "no such file or folder"),
    ("bad_csv", "line 2: yaw 'north' is not a number"),
    ("missing_column", r"lacks the columns ['yaw']"),
    ("all_fail", "every one of the 1 trajectory row(s) failed (above)"),
    ("bad_range", "must have each minimum below its maximum"),
    ("float32_tile", "its coordinates are stored with a step of 0.5 m"),
])
def test_bad_input_is_one_line_and_status_2(case: str, message: str, tiles: Path, tmp_path: Path, capsys) -> None:
    from tests.service.formats_util import ply_bytes

    csv = trajectory(tmp_path, [f"{N0 + 50},{E0 + 95},101.8,0"], header="northing,easting,height,yaw")
    args = [str(tiles), "--trajectory", str(csv), "--out", str(tmp_path / "out.tar"), "--range", *map(str, RANGE)]
    if case == "missing_tile":
        args[0] = str(tmp_path / "nowhere.las")
    elif case == "bad_csv":
        trajectory(tmp_path, ["1,2,3,north"], header="northing,easting,height,yaw")
    elif case == "missing_column":
        trajectory(tmp_path, ["1,2,3"], header="northing,easting,height")
    elif case == "all_fail":
        trajectory(tmp_path, ["1,2,3,0"], header="northing,easting,height,yaw")
    elif case == "bad_range":
        args[-3] = "-100"  # x_max below x_min
    elif case == "float32_tile":
        (tiles / "f32.ply").write_bytes(ply_bytes(ground(E0, E0 + 5, seed=3).astype(np.float32),
                                                  "binary_little_endian"))
    assert main(["georef", *args]) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("vxp georef: error: ") and message in last and "Traceback" not in err
    assert not (tmp_path / "out.tar").exists() and not list(tmp_path.glob("*.tmp"))
