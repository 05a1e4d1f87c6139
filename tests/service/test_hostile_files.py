"""Files whose headers lie about their counts (issue 34, item 1): every parser bounds them by the file's own size
before trusting them, so each is refused with a 4xx naming the file and the problem, in bounded time and memory.

The decodes run in a child process with a 30 s timeout and a 2 GiB address-space limit, and the HTTP cases against
a `vxp serve` subprocess that is killed afterwards: a parser that obeys a lying header fails the test by its bound
instead of hanging it or eating the machine's memory.
"""

from __future__ import annotations

import io
import os
import re
import resource
import signal
import struct
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.service.conftest import ADMIN, cloud_array
from tests.service.formats_util import las_bytes, npy_of, ply_bytes
from tests.service.test_durability import Server
from vxp.bench.faults import MIB, memory, vlr_bomb

BOUND_S = 30  # generous: each refusal takes milliseconds; a parser that obeys the header never answers
REPOSITORY = Path(__file__).resolve().parents[2]
DECODE = """
import sys
from pathlib import Path
from service.errors import ServiceError
from service.formats import Limits, decode
try:
    decoded = decode(Path(sys.argv[1]).read_bytes(), Limits(int(sys.argv[2]), 50_000_000), sys.argv[3])
except ServiceError as err:
    print(err.status, err.message)
else:
    print("accepted", list(decoded.array.shape))
"""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))


def decode_bounded(tmp_path: Path, data: bytes, name: str = "hostile.las", max_points: int = 2_000_000) -> str:
    """What decode says of `data` ("<status> <message>" or "accepted [shape]"), in a bounded child process."""
    path = tmp_path / "upload"
    path.write_bytes(data)
    env = {**os.environ, "PYTHONPATH": str(REPOSITORY)}
    result = subprocess.run([sys.executable, "-c", DECODE, str(path), str(max_points), name], check=False,
                            capture_output=True, text=True, timeout=BOUND_S, preexec_fn=_limit_memory,
                            cwd=REPOSITORY, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout.strip()


def las(version: str = "1.2", compress: bool = False, n: int = 100) -> bytearray:
    if version == "1.2":
        return bytearray(las_bytes(cloud_array(0, n).astype(np.float64), compress=compress))
    import laspy

    out = laspy.create(point_format=6, file_version=version)
    points = cloud_array(0, n)
    out.x, out.y, out.z = points[:, 0], points[:, 1], points[:, 2]
    buffer = io.BytesIO()
    out.write(buffer, do_compress=compress, laz_backend=laspy.LazBackend.Lazrs if compress else None)
    return bytearray(buffer.getvalue())


def patched(data: bytearray, offset: int, fmt: str, *values: object) -> bytes:
    struct.pack_into(fmt, data, offset, *values)
    return bytes(data)


@pytest.mark.parametrize(("data", "problem"), [
    (vlr_bomb(), r"announces 4294967295 VLRs"),
    (patched(las(compress=True), 100, "<I", 0xFFFFFFFF), r"announces 4294967295 VLRs"),
    (patched(las("1.4"), 235, "<QI", 10**12, 1), r"first EVLR starts at 1000000000000"),
    (patched(las("1.4"), 235, "<QI", 0, 0xFFFFFFFF), r"first EVLR starts at 0"),
    (patched(las(), 107, "<I", 1_500_000), r"announces 1500000 points \(51000000 bytes\)"),
    (patched(las("1.4"), 247, "<Q", 1_900_000), r"announces 1900000 points"),
    (patched(las(), 94, "<H", 0xFFFF), r"header size 65535 is not between"),
    (patched(las(), 96, "<I", 0xFFFFFFF0), r"offset to the point data, 4294967280"),
], ids=["vlrs", "laz-vlrs", "evlr-past-end", "evlrs-count", "points-past-size", "points-1.4", "header-size",
        "point-offset"])
def test_a_las_header_that_lies_is_refused_by_the_file_size(tmp_path: Path, data: bytes, problem: str) -> None:
    answer = decode_bounded(tmp_path, data)
    assert answer.startswith("422 hostile.las is not a valid LAS point cloud:"), answer
    assert re.search(problem, answer), answer


def test_a_vlr_whose_payload_runs_past_the_point_data_is_refused(tmp_path: Path) -> None:
    data = las()
    struct.pack_into("<I", data, 100, 1)  # one VLR: its 54-byte header, announcing 60000 bytes after it
    header_size = struct.unpack_from("<H", data, 94)[0]
    struct.pack_into("<H16sHH32s", data, header_size, 0, b"x", 1, 60000, b"")
    struct.pack_into("<I", data, 96, header_size + 54)
    answer = decode_bounded(tmp_path, bytes(data))
    assert "VLR 1 of 1 announces 60000 bytes, past the point data" in answer, answer


def test_a_laz_tile_announcing_more_points_than_it_holds_is_refused_without_allocating_them(tmp_path: Path) -> None:
    # A tile may hold 200 million points (service/georef.py): read at once, 150 million would be allocated first.
    data = patched(las(compress=True, n=1000), 107, "<I", 150_000_000)
    answer = decode_bounded(tmp_path, data, "tile.laz", max_points=200_000_000)
    assert answer.startswith("422 tile.laz is not a valid LAS point cloud"), answer


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_a_ply_vertex_count_past_the_file_size_is_refused(tmp_path: Path, fmt: str) -> None:
    data = ply_bytes(cloud_array(0, 10), fmt).replace(b"element vertex 10\n", b"element vertex 1999999\n")
    answer = decode_bounded(tmp_path, data, "hostile.ply")
    assert answer.startswith("422 hostile.ply is not a valid PLY point cloud: the header announces 1999999"), answer


def test_a_truncated_npy_is_refused(tmp_path: Path) -> None:
    data = npy_of(cloud_array(0, 1000))
    answer = decode_bounded(tmp_path, data[: len(data) // 2], "hostile.npy")
    assert answer.startswith("422 hostile.npy is not a valid NPY point cloud: the header announces shape"), answer


@pytest.fixture
def server(artifacts: Path, tmp_path: Path):
    served = Server(artifacts, tmp_path / "store", tmp_path / "server.log")
    served.start()
    yield served
    if served.process is not None and served.process.poll() is None:
        os.kill(served.process.pid, signal.SIGKILL)  # a server stuck in a parser ignores SIGTERM (issue 34)
        served.process.wait()


def test_the_vlr_bomb_is_answered_4xx_on_every_upload_path_in_bounded_time_and_memory(server: Server) -> None:
    headers = {"Authorization": f"Bearer {ADMIN}"}
    with httpx.Client(base_url=server.url, timeout=BOUND_S) as client:
        assert client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=headers).status_code == 201
        good = las_bytes(cloud_array(1).astype(np.float64))
        assert client.post("/v1/encode", files={"file": ("good.las", good)}).status_code == 200  # warm-up
        assert server.process is not None
        before = memory(server.process.pid)["VmRSS"] / MIB
        requests = [("/v1/encode", {}, {}), ("/v1/maps/m/query", {}, {}),
                    ("/v1/maps/m/places", {"northing": "1", "easting": "2"}, headers)]
        for path, form, auth in requests:
            answer = client.post(path, files={"file": ("bomb.las", vlr_bomb())}, data=form, headers=auth)
            assert answer.status_code == 422, (path, answer.text)
            assert "bomb.las is not a valid LAS point cloud" in answer.json()["error"], answer.text
            assert "4294967295 VLRs" in answer.json()["error"], answer.text
        assert memory(server.process.pid)["VmRSS"] / MIB - before <= 50  # MiB: the target
