"""The OpenAPI spec tells the truth about the running service: `schemathesis run --checks all` against a real
`vxp serve` process (default settings, so reads are open, plus an admin token) finds no failure. Nothing is
excluded; schemathesis.toml at the repository root says, per upload operation, why 415/422 are right answers to
schema-valid bytes. The number of cases per operation is bounded to keep the test to about a minute."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis.cli  # a dev dependency: without it the test fails, it never skips

from tests.service.conftest import ADMIN, build_artifacts, npy_bytes

ROOT = Path(__file__).resolve().parents[2]
CASES_PER_OPERATION = 40


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def served(tmp_path: Path) -> Iterator[str]:
    """The base URL of a `vxp serve` process over tiny artifacts, ready, with a map of three places; always ended."""
    env = {key: value for key, value in os.environ.items() if not key.startswith("VXP_")}  # default settings
    env.update(VXP_ADMIN_TOKEN=ADMIN, VXP_THREADS="1")
    port = _free_port()
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [sys.executable, "-m", "service", "--artifacts", str(build_artifacts(tmp_path / "artifacts")),
             "--store", str(tmp_path / "store"), "--port", str(port), "--log-level", "warning"],
            env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
        )
    try:
        url = f"http://127.0.0.1:{port}"
        _wait_ready(url, process, log)
        headers = {"Authorization": f"Bearer {ADMIN}"}
        with httpx.Client(base_url=url, headers=headers) as client:
            client.post("/v1/maps", json={"name": "town-day", "modality": "cloud"}).raise_for_status()
            for i in range(3):
                client.post("/v1/maps/town-day/places", files={"file": ("c.npy", npy_bytes(i))},
                            data={"northing": i, "easting": 0}).raise_for_status()
        yield url
    finally:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _wait_ready(url: str, process: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        assert process.poll() is None, f"vxp serve exited with {process.returncode}:\n{log.read_text()}"
        try:
            if httpx.get(f"{url}/v1/ready").status_code == 200:
                return
        except httpx.TransportError:  # not listening yet
            pass
        assert time.monotonic() < deadline, f"vxp serve did not become ready:\n{log.read_text()}"
        time.sleep(0.2)


@pytest.mark.slow
def test_the_running_service_conforms_to_its_spec(served: str, tmp_path: Path) -> None:
    spec = httpx.get(f"{served}/openapi.json").json()
    operations = sum(len(path) for path in spec["paths"].values())
    report = tmp_path / "report.json"
    result = subprocess.run(
        [sys.executable, "-m", schemathesis.cli.__name__, "--config-file", str(ROOT / "schemathesis.toml"),
         "--no-color", "run", f"{served}/openapi.json", "--checks", "all",
         "--header", f"Authorization: Bearer {ADMIN}", "--max-examples", str(CASES_PER_OPERATION),
         "--seed", "0", "--workers", "1", "--report", "json", "--report-json-path", str(report)],
        cwd=tmp_path, capture_output=True, text=True, timeout=600, check=False,
    )
    if result.returncode != 0:  # the failures, each with a curl line that reproduces it, and the summary
        pytest.fail(f"schemathesis exited with {result.returncode}:\n{result.stdout}\n{result.stderr}", pytrace=False)
    summary = json.loads(report.read_text())
    assert summary["operations"]["tested"] == operations, result.stdout
    assert all(phase["status"] == "success" for phase in summary["phases"].values()), result.stdout
