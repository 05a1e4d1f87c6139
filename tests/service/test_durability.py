"""An acknowledged place is never lost: the server is killed (SIGKILL) at random moments during single and bulk
uploads and restarted; every acknowledged place must be there, none twice, the index must agree with the record,
and queries must answer as before the kill.
"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.service.conftest import ADMIN, npy_bytes
from tests.service.test_jobs import tar_archive

HEADERS = {"Authorization": f"Bearer {ADMIN}"}
BULK_ROWS = 400  # enough rows that the kill, once the job has made progress, lands mid-job
BULK_NORTHING = 100_000.0  # bulk rows are told apart from single uploads by their northing
UPLOADS_BEFORE_KILL = 6  # per single-upload cycle, so that the record checked after the kills is not trivially small


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Server:
    """`python -m service` in a subprocess, the way `vxp serve` runs it."""

    def __init__(self, artifacts: Path, store: Path, log: Path) -> None:
        self.args = [sys.executable, "-m", "service", "--artifacts", str(artifacts), "--store", str(store),
                     "--log-level", "warning"]
        self.env = {**os.environ, "VXP_ADMIN_TOKEN": ADMIN, "VXP_THREADS": "1", "VXP_INDEX_SAVE_SECONDS": "0.3"}
        self.log = log
        self.process: subprocess.Popen | None = None
        self.url = ""

    def start(self) -> None:
        port = free_port()
        self.url = f"http://127.0.0.1:{port}"
        with open(self.log, "ab") as log:
            self.process = subprocess.Popen([*self.args, "--port", str(port)], env=self.env, stdout=log, stderr=log)
        deadline = time.monotonic() + 60
        while True:
            assert self.process.poll() is None, self.log.read_text()[-3000:]
            try:
                if httpx.get(f"{self.url}/v1/ready", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "server did not become ready"
            time.sleep(0.1)

    def kill(self) -> None:
        assert self.process is not None
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)


class Uploader(threading.Thread):
    """Uploads place i (cloud seed i at northing i) for i = start, start+1, ... until the server dies (or `stop` is
    set: then the last upload is acknowledged before it returns)."""

    def __init__(self, url: str, start: int, acknowledged: dict[int, int], stop: threading.Event | None = None) -> None:
        super().__init__(daemon=True)
        self.url, self.next, self.acknowledged = url, start, acknowledged
        self.stop = stop or threading.Event()

    def run(self) -> None:
        with httpx.Client(base_url=self.url, headers=HEADERS, timeout=30) as client:
            while not self.stop.is_set():
                try:
                    response = client.post("/v1/maps/m/places", files={"file": ("c.npy", npy_bytes(self.next, n=64))},
                                           data={"northing": self.next, "easting": 0.0})
                except httpx.TransportError:
                    return  # killed mid-request: place `next` is unacknowledged and is retried next cycle
                assert response.status_code in (200, 201), response.text
                self.acknowledged[response.json()["id"]] = self.next
                self.next += 1


def wait_until_running(url: str, job_id: str) -> None:
    """Returns once the job has recorded progress; fails if it finished first (then BULK_ROWS is too few)."""
    deadline = time.monotonic() + 60
    with httpx.Client(base_url=url, headers=HEADERS, timeout=10) as client:
        while (job := client.get(f"/v1/jobs/{job_id}").json())["processed"] == 0:
            assert job["status"] in ("queued", "running") and time.monotonic() < deadline, job
            time.sleep(0.005)
    assert job["status"] == "running", f"the bulk job ended before the kill: {job}"


def all_places(client: httpx.Client) -> list[dict]:
    places, offset = [], 0
    while True:
        page = client.get("/v1/maps/m/places", params={"offset": offset, "limit": 1000}).json()["places"]
        places += page
        if len(page) < 1000:
            return places
        offset += 1000


def answers(client: httpx.Client) -> list[list[tuple[int, float]]]:
    results = []
    for seed in range(5000, 5004):
        body = client.post("/v1/maps/m/query", files={"file": ("q.npy", npy_bytes(seed, n=64))}, data={"k": 5}).json()
        results.append([(r["place"]["id"], round(r["distance"], 4)) for r in body["results"]])
    return results


def check_record(client: httpx.Client, acknowledged: dict[int, int], bulk_jobs: list[str]) -> None:
    for job_id in bulk_jobs:  # an acknowledged job resumes after the restart and finishes
        deadline = time.monotonic() + 60
        while (job := client.get(f"/v1/jobs/{job_id}").json())["status"] != "done":
            assert job["status"] != "failed" and time.monotonic() < deadline, job
            time.sleep(0.1)
        assert job["starts"] >= 2, "the kill was meant to interrupt the bulk job"
        assert job["added"] + job["existing"] == BULK_ROWS and job["failed"] == 0
    places = all_places(client)
    by_id = {p["id"]: p for p in places}
    for place_id, seed in acknowledged.items():
        assert place_id in by_id, f"acknowledged place {place_id} (upload {seed}) was lost"
        assert by_id[place_id]["northing"] == seed
    northings = [p["northing"] for p in places]
    assert len(northings) == len(set(northings)), "a place was recorded twice"
    bulk = [n for n in northings if n >= BULK_NORTHING]
    assert len(bulk) == (BULK_ROWS if bulk_jobs else 0)
    shown = client.get("/v1/maps/m").json()
    assert shown["size"] == shown["index_size"] == len(places)
    for place_id, seed in random.Random(len(places)).sample(sorted(acknowledged.items()), min(15, len(acknowledged))):
        top = client.post("/v1/maps/m/query", files={"file": ("q.npy", npy_bytes(seed, n=64))},
                          data={"k": 1}).json()["results"][0]
        assert top["place"]["id"] == place_id and top["distance"] < 1e-4, "the index disagrees with the record"


@pytest.mark.slow
def test_sigkill_during_uploads_loses_nothing(artifacts: Path, tmp_path: Path) -> None:
    rng = random.Random(20261212)
    server = Server(artifacts, tmp_path / "store", tmp_path / "server.log")
    acknowledged: dict[int, int] = {}
    bulk_jobs: list[str] = []
    next_upload = 0
    try:
        server.start()
        httpx.post(f"{server.url}/v1/maps", json={"name": "m", "modality": "cloud"}, headers=HEADERS).raise_for_status()
        for cycle in range(3):
            if cycle == 1:  # a bulk job running while the server is killed
                rows = {f"b/{j}.npy": npy_bytes(90_000 + j, n=64) for j in range(BULK_ROWS)}
                rows["places.csv"] = ("file,northing,easting\n" + "".join(
                    f"b/{j}.npy,{BULK_NORTHING + j},0\n" for j in range(BULK_ROWS))).encode()
                response = httpx.post(f"{server.url}/v1/maps/m/places/bulk",
                                      files={"archive": ("a.tgz", tar_archive(rows))}, headers=HEADERS)
                assert response.status_code == 202, response.text
                bulk_jobs.append(response.json()["id"])
            uploader = Uploader(server.url, next_upload, acknowledged)
            before = len(acknowledged)
            uploader.start()
            if cycle == 1:  # once the job is under way (its first progress write), and before it ends
                wait_until_running(server.url, bulk_jobs[-1])
                time.sleep(rng.uniform(0.0, 0.02))
            else:  # a random moment after a few uploads: a slow machine's first encodes must not decide the timing
                deadline = time.monotonic() + 60
                while len(acknowledged) < before + UPLOADS_BEFORE_KILL:
                    assert uploader.is_alive() and time.monotonic() < deadline, "uploads did not get through"
                    time.sleep(0.01)
                time.sleep(rng.uniform(0.0, 0.5))
            server.kill()
            uploader.join(timeout=30)
            next_upload = uploader.next
            server.start()
            with httpx.Client(base_url=server.url, timeout=30) as client:
                check_record(client, acknowledged, bulk_jobs)
        assert len(acknowledged) > 10
        with httpx.Client(base_url=server.url, timeout=30) as client:
            before = answers(client)
        server.kill()  # with nothing in flight: the saved or rebuilt index must answer the same
        server.start()
        with httpx.Client(base_url=server.url, timeout=30) as client:
            assert answers(client) == before
            check_record(client, acknowledged, bulk_jobs)
    finally:
        server.stop()
