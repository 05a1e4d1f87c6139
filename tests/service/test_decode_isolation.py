"""Decoding runs in worker processes that a deadline kills and a memory cap bounds (service/decoding.py), under a
memory budget of concurrent decodes (service/admission.py); archive listings stop at a bomb (service/archives.py).

A decode that hangs is made deterministic by a slow decoder given to the pool in place of the real one (the pool
runs a named function; the worker imports this module to find it), not by a pathological file that the parsers'
own bounds may refuse first.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from PIL import Image

from service.archives import list_members
from tests.service.conftest import ADMIN, png_bytes
from tests.service.test_durability import Server
from vxp.bench.faults import gzip_bomb, memory

HEADERS = {"Authorization": f"Bearer {ADMIN}"}
MIB = 1 << 20


def slow_decode(*_: object) -> None:
    """Stands in for service.decoding.decode_upload in a worker: a decode that never finishes."""
    time.sleep(3600)


def big_png(side: int = 7000) -> bytes:
    """A grey side x side PNG: some 50 KB on disk, side * side * 14 bytes to decode and fit."""
    buffer = io.BytesIO()
    Image.new("L", (side, side)).save(buffer, format="PNG")
    return buffer.getvalue()


def encode(client, data: bytes, name: str = "x.png"):
    return client.post("/v1/encode", files={"file": (name, data)})


def test_a_decode_past_the_deadline_is_killed_and_the_next_request_works(make_client, monkeypatch) -> None:
    client = make_client(decode_workers="1", decode_seconds="1")
    pool = client.app.state.retrieval.pool
    worker = next(iter(pool._all)).process
    monkeypatch.setattr("service.retrieval.decode_upload", slow_decode)
    start = time.monotonic()
    response = encode(client, png_bytes(0), "stuck.png")
    assert time.monotonic() - start < 30
    assert response.status_code == 422, response.text
    assert "stuck.png" in response.json()["error"] and "VXP_DECODE_SECONDS" in response.json()["error"]
    worker.join(timeout=10)
    assert worker.exitcode == -signal.SIGKILL  # killed, not abandoned
    monkeypatch.undo()
    assert encode(client, png_bytes(1)).status_code == 200


def test_a_decode_over_the_memory_cap_is_413_and_its_worker_is_replaced(make_client) -> None:
    client = make_client(decode_workers="1", decode_memory_bytes=str(64 * MIB))
    pool = client.app.state.retrieval.pool
    before = {w.process.pid for w in pool._all}
    response = encode(client, big_png(), "huge.png")
    assert response.status_code == 413, response.text
    assert "huge.png" in response.json()["error"] and "VXP_DECODE_MEMORY_BYTES" in response.json()["error"]
    assert {w.process.pid for w in pool._all}.isdisjoint(before)
    assert encode(client, png_bytes(2)).status_code == 200


def test_a_decode_over_the_whole_budget_is_413_naming_it(make_client) -> None:
    client = make_client(decode_budget_bytes=str(100 * MIB))
    response = encode(client, big_png(), "huge.png")
    assert response.status_code == 413, response.text
    assert "huge.png" in response.json()["error"] and "VXP_DECODE_BUDGET_BYTES" in response.json()["error"]


def test_eight_concurrent_7000_pixel_pngs_stay_inside_the_budget(artifacts: Path, tmp_path: Path) -> None:
    """Each costs some 650 MiB to decode; decoded in the server's threads, eight of them took GiBs (issue item 6).
    In workers, under a 1 GiB budget, the server's own peak RSS stays below its baseline plus the budget, and every
    request is answered: 200, or 503 with Retry-After."""
    budget = 1024 * MIB
    server = Server(artifacts, tmp_path / "store", tmp_path / "server.log")
    server.env.update(VXP_DECODE_WORKERS="2", VXP_DECODE_BUDGET_BYTES=str(budget), VXP_DECODE_WAIT_SECONDS="2")
    server.start()
    try:
        assert server.process is not None
        with httpx.Client(base_url=server.url, timeout=120) as client:
            assert encode(client, png_bytes(0)).status_code == 200
            baseline = memory(server.process.pid)["VmRSS"]
            data = big_png()
            with ThreadPoolExecutor(8) as threads:
                responses = list(threads.map(lambda _: encode(client, data), range(8)))
        assert all(r.status_code in (200, 503) for r in responses), [r.text for r in responses]
        assert any(r.status_code == 200 for r in responses)
        assert all("retry-after" in r.headers for r in responses if r.status_code == 503)
        assert memory(server.process.pid)["VmHWM"] < baseline + budget
    finally:
        server.stop()


def test_sigterm_during_a_stuck_decode_ends_the_server(artifacts: Path, tmp_path: Path) -> None:
    """The server, its decoder replaced by one that never finishes, is sent SIGTERM while a request waits on it:
    the worker is killed at the deadline and the process ends, instead of waiting on the decode for good."""
    server = Server(artifacts, tmp_path / "store", tmp_path / "server.log")
    run_with_slow_decoder = ("import sys, service.retrieval, tests.service.test_decode_isolation as t;"
                             " service.retrieval.decode_upload = t.slow_decode;"
                             " from service.cli import main; sys.exit(main(sys.argv[1:]))")
    server.args = [sys.executable, "-c", run_with_slow_decoder, *server.args[3:]]
    server.env.update(VXP_DECODE_WORKERS="1", VXP_DECODE_SECONDS="5",
                      PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[2]), *sys.path]))
    server.start()
    answers: list[httpx.Response | Exception] = []

    def stuck_request() -> None:
        try:
            answers.append(encode(httpx.Client(base_url=server.url, timeout=60), png_bytes(0), "stuck.png"))
        except httpx.HTTPError as err:
            answers.append(err)

    request = threading.Thread(target=stuck_request)
    request.start()
    time.sleep(1.0)  # the request is in its decode
    assert server.process is not None
    server.process.send_signal(signal.SIGTERM)
    try:
        server.process.wait(timeout=40)
    except subprocess.TimeoutExpired:
        server.process.kill()
        pytest.fail("SIGTERM did not end the server during a stuck decode")
    request.join(timeout=30)
    answer = answers[0]
    assert not isinstance(answer, httpx.Response) or answer.status_code == 422, answer


def test_a_gzip_bomb_is_refused_at_its_listing(make_client, tmp_path: Path) -> None:
    """256 MiB of zeros in an archive of a few hundred KB: within the unpacked limit (8 GiB), but the listing would
    decompress it all in the request; it is refused at the member's header instead."""
    bomb = gzip_bomb(tmp_path / "bomb.tar.gz", 256 * MIB)
    assert bomb.stat().st_size < 2 * MIB
    with pytest.raises(Exception, match="times its size"):
        list_members(bomb, 100_000, 8192 * MIB)
    client = make_client()
    assert client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=HEADERS).status_code == 201
    with open(bomb, "rb") as archive:
        response = client.post("/v1/maps/m/places/bulk", files={"archive": ("bomb.tar.gz", archive)}, headers=HEADERS)
    assert response.status_code == 413, response.text
    assert "zeros.npy" in response.json()["error"] and "times its size" in response.json()["error"]
