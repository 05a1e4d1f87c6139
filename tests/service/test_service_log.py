"""`vxp serve` prints the service's own log lines (the `vxp` loggers) at the configured level, one line each with
a timestamp, its level and the logger's name, next to uvicorn's access log; a store whose record cannot be read
stops the start with one line, not a trace."""

from __future__ import annotations

import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import httpx

from tests.service.conftest import ADMIN
from tests.service.test_durability import Server, free_port

LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d[+-]\d{4} (INFO|WARNING|ERROR|DEBUG) vxp\.service: ", re.M)


def served_log(artifacts: Path, store: Path, log: Path, level: str) -> str:
    """Start `vxp serve` on the store at `level`, create a map (once), stop it; what it printed."""
    server = Server(artifacts, store, log)
    server.args[server.args.index("--log-level") + 1] = level
    server.start()
    try:
        httpx.post(f"{server.url}/v1/maps", json={"name": "m", "modality": "cloud"},
                   headers={"Authorization": f"Bearer {ADMIN}"}, timeout=10)
    finally:
        server.stop()
    return log.read_text()


def test_the_service_prints_its_own_lines_with_a_timestamp(artifacts: Path, tmp_path: Path) -> None:
    served_log(artifacts, tmp_path / "store", tmp_path / "first.log", "info")
    text = served_log(artifacts, tmp_path / "store", tmp_path / "second.log", "info")  # loads map m's index
    lines = [line for line in text.splitlines() if LINE.match(line)]
    assert any("map m: index" in line for line in lines), text[-3000:]
    assert '"POST /v1/maps HTTP/1.1" 409' in text  # uvicorn's access log goes on (m exists the second time)


def test_the_level_is_the_one_configured(artifacts: Path, tmp_path: Path) -> None:
    text = served_log(artifacts, tmp_path / "store", tmp_path / "server.log", "warning")
    assert "map m: index" not in text and "POST /v1/maps" not in text


def serve(artifacts: Path, store: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service", "--artifacts", str(artifacts), "--store", str(store),
                           "--port", str(free_port())], capture_output=True, text=True, timeout=120, check=False)


def test_a_garbage_store_file_is_one_line(artifacts: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    store.mkdir()
    (store / "vxp.sqlite3").write_bytes(b"this is not an SQLite database, it was overwritten\n" * 200)
    result = serve(artifacts, store)
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("vxp serve: error:")]
    assert len(errors) == 1 and str(store / "vxp.sqlite3") in errors[0] and "backup" in errors[0], result.stderr


def test_a_store_of_a_newer_version_is_one_line(artifacts: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    store.mkdir()
    with sqlite3.connect(store / "vxp.sqlite3") as conn:
        conn.execute("PRAGMA user_version = 999")
    result = serve(artifacts, store)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "vxp serve: error:" in result.stderr and "schema version 999" in result.stderr
