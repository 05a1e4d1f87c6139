"""Time to answer and server RSS growth for the LAS whose header announces 0xFFFFFFFF VLRs (issue 34, item 1),
against a `python -m service` subprocess over the tests' tiny artifacts; the figures of benchmarks/service-faults.md.

Run from the repository root: PYTHONPATH=$PWD python benchmarks/hostile_files.py [REQUESTS_PER_PATH]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import httpx

from tests.service.conftest import ADMIN, build_artifacts
from tests.service.test_durability import Server
from tests.service.test_hostile_files import _rss_mib, vlr_bomb

PATHS = [("/v1/encode", {}, False), ("/v1/maps/m/query", {}, False),
         ("/v1/maps/m/places", {"northing": "1", "easting": "2"}, True)]


def main(requests: int) -> None:
    root = Path(tempfile.mkdtemp())
    server = Server(build_artifacts(root / "artifacts"), root / "store", root / "server.log")
    server.start()
    assert server.process is not None
    admin = {"Authorization": f"Bearer {ADMIN}"}
    bomb = vlr_bomb()
    try:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=admin)
            client.post("/v1/encode", files={"file": ("bomb.las", bomb)})  # warm-up: imports laspy
            before = _rss_mib(server.process.pid)
            for path, form, needs_admin in PATHS:
                times = []
                for _ in range(requests):
                    start = time.perf_counter()
                    answer = client.post(path, files={"file": ("bomb.las", bomb)}, data=form,
                                         headers=admin if needs_admin else {})
                    times.append(time.perf_counter() - start)
                    assert answer.status_code == 422, answer.text
                times.sort()
                print(f"{path}: {len(bomb)}-byte LAS, {requests} x {answer.status_code}, median"
                      f" {times[len(times) // 2] * 1e3:.1f} ms, max {times[-1] * 1e3:.1f} ms")
            after = _rss_mib(server.process.pid)
            print(f"server RSS {before:.1f} MiB before, {after:.1f} MiB after {requests * len(PATHS)} requests:"
                  f" {after - before:+.1f} MiB")
            print(f"answer: {answer.json()['error']}")
    finally:
        server.stop()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20)
