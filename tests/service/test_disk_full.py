"""A full disk, for real: the store (and the temporary folder uploads are spooled to) on a small tmpfs, filled with a
file. Writes are answered 507 naming the folder, never 500; a running bulk job pauses, keeps its archive and
finishes exactly once space returns; the index-save thread logs its failures and saves again later; shutdown on a
full disk completes.

Mounting a tmpfs needs root (CI runs the tests as root): without it these tests fail, saying so; they never skip.
"""

from __future__ import annotations

import errno
import logging
import os
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import faiss
import pytest

from tests.service.conftest import admin, npy_bytes
from tests.service.test_api import make_map
from tests.service.test_jobs import submit, tar_archive
from tests.service.test_jobs_admin import FINISHED, archives, job_places

ROWS = 200
MIB = 1 << 20


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[[Path, str], Path]]:
    """mount(folder, size): a tmpfs of that size mounted on the folder (created), unmounted at teardown."""
    mounted: list[Path] = []

    def mount(folder: Path, size: str) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                              check=False, capture_output=True, text=True)
        if done.returncode != 0:
            pytest.fail(f"the disk-full tests need root, to mount a tmpfs (CI runs them as root): mount said"
                        f" {done.stderr.strip() or done.returncode}")
        mounted.append(folder)
        return folder

    yield mount
    for folder in reversed(mounted):
        if subprocess.run(["umount", str(folder)], check=False, capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(folder)], check=True)  # a file still open: detach it


def fill(folder: Path, leave: int = 0) -> Path:
    """A new file (fill, fill1, ...) that takes the free space of folder's file system but `leave` bytes."""
    path = folder / f"fill{len(list(folder.glob('fill*'))) or ''}"
    stats = os.statvfs(folder)
    todo = max(stats.f_bavail * stats.f_frsize - leave, 0)
    block = bytes(MIB)
    with open(path, "ab") as out:
        try:
            while todo > 0:
                todo -= out.write(block[:min(todo, MIB)])
                out.flush()
        except OSError as err:
            assert err.errno == errno.ENOSPC
    return path


def job_archive(seed: int = 0) -> bytes:
    members = {f"c/{i:03d}.npy": npy_bytes(seed + i, n=64) for i in range(ROWS)}
    members["places.csv"] = ("file,northing,easting\n" + "".join(
        f"c/{i:03d}.npy,{1000 + i},0\n" for i in range(ROWS))).encode()
    return tar_archive(members, mode="w")


def add_place(client, seed: int):
    return client.post("/v1/maps/m/places", files={"file": ("c.npy", npy_bytes(seed, n=64))},
                       data={"northing": seed, "easting": 0.0}, headers=admin())


def wait_for(what: str, condition: Callable[[], bool], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_a_full_disk_is_507_and_a_job_pauses_then_finishes_exactly(
        make_client, tmp_path: Path, tmpfs, monkeypatch: pytest.MonkeyPatch) -> None:
    disk = tmpfs(tmp_path / "disk", "8m")
    spool = disk / "tmp"
    spool.mkdir()
    store = disk / "store"
    client = make_client(store=str(store), max_body_bytes=str(MIB), index_save_seconds="0.1")
    # Where Starlette spools an upload past max_body_bytes; set after the start, as the decode workers' forkserver
    # (one per process, for every later test too) puts its socket in the temporary folder of its start.
    monkeypatch.setattr(tempfile, "tempdir", str(spool))
    make_map(client, "m", "cloud")
    assert add_place(client, 1).status_code == 201
    archive = job_archive()
    fill(disk, leave=len(archive) + 64 * 1024)  # room for the archive and a few rows
    job_id = submit(client, archive).json()["id"]
    wait_for("the job to pause", lambda: client.get(f"/v1/jobs/{job_id}").json()["status"] != "running")
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["status"] == "paused", job
    assert job["processed"] < ROWS and job["added"] == job["processed"] == job_places(store, job_id)
    assert str(store) in job["note"] and "free space" in job["note"]
    assert archives(store) == [f"{job_id}.archive"]  # kept, to resume from

    # SQLite reuses what a failed commit left allocated in its WAL file: small writes may still get through, until
    # that is used up too. Each is answered 201 or 507, never 500.
    fill(disk, leave=0)
    singles = 0
    while (answer := add_place(client, 10_000 + singles)).status_code != 507:
        assert answer.status_code == 201 and singles < 100, answer.text
        singles += 1
    assert str(store) in answer.json()["error"] and "free space" in answer.json()["error"]
    # Each other write is 507 naming the folder, or done where it still fits in pages SQLite already holds (a map's
    # row is smaller than a place's); never a 500. Reads still answer.
    writes = {
        "place": (lambda: add_place(client, 2), 201),
        "map": (lambda: client.post("/v1/maps", json={"name": "other", "modality": "cloud"}, headers=admin()), 201),
        "delete": (lambda: client.delete("/v1/maps/m/places/1", headers=admin()), 204),
        "job": (lambda: submit(client, tar_archive({"c.npy": npy_bytes(3), "places.csv": b"file,northing,easting\n"
                                                                                          b"c.npy,1,2\n"})), 202),
    }
    done = set()
    for what, (write, success) in writes.items():
        answer = write()
        assert answer.status_code in (success, 507), (what, answer.text)
        if answer.status_code == 507:
            assert str(store) in answer.json()["error"] and "free space" in answer.json()["error"]
        else:
            done.add(what)
    print(f"disk full: writes still done after the first 507: {sorted(done) or 'none'}")
    spooled = submit(client, tar_archive({"big.bin": os.urandom(2 * MIB), "c.npy": npy_bytes(3),
                                          "places.csv": b"file,northing,easting\nc.npy,1,2\n"}, mode="w"))
    assert spooled.status_code == 507, spooled.text
    assert str(spool) in spooled.json()["error"] and "temporary folder" in spooled.json()["error"]
    assert client.get("/v1/maps/m").status_code == 200
    assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "paused"  # still waiting, not failed

    paused_at = client.get(f"/v1/jobs/{job_id}").json()["processed"]
    for path in disk.glob("fill*"):
        path.unlink()  # space returns: the job goes on by itself and finishes exactly
    freed = time.monotonic()
    wait_for("the job to finish", lambda: client.get(f"/v1/jobs/{job_id}").json()["status"] in FINISHED)
    job = client.get(f"/v1/jobs/{job_id}").json()
    print(f"disk full: job paused after {paused_at}/{ROWS} rows, {singles} single uploads got through before the"
          f" first 507, 5 more writes 507, done {time.monotonic() - freed:.1f} s after space returned,"
          f" counts {job['added']}/{job['existing']}/{job['failed']} of {job['total']}")
    assert (job["status"], job["processed"], job["added"], job["existing"], job["failed"], job["starts"]) == (
        "done", ROWS, ROWS, 0, 0, 1)
    assert job_places(store, job_id) == ROWS and job["errors"] == []
    assert client.get("/v1/maps/m").json()["size"] == ROWS + 1 + singles + ("place" in done) - ("delete" in done)
    assert add_place(client, 2).status_code == (200 if "place" in done else 201)
    wait_for("every job's archive to be deleted", lambda: archives(store) == [])  # one accepted on the full disk too


def test_the_index_save_thread_survives_a_full_disk_and_shutdown_completes(
        make_client, tmp_path: Path, tmpfs, caplog: pytest.LogCaptureFixture) -> None:
    disk = tmpfs(tmp_path / "disk", "8m")
    store = disk / "store"
    indexes = tmpfs(store / "indexes", "1m")  # the index files alone fill up: places can still be recorded
    index_file = indexes / "map_1.faiss"

    def saved() -> int:
        return faiss.read_index(str(index_file)).ntotal if index_file.exists() else -1

    caplog.set_level(logging.WARNING, logger="vxp.service")
    client = make_client(store=str(store), index_save_seconds="0.1")
    make_map(client, "m", "cloud")
    assert add_place(client, 1).status_code == 201
    wait_for("the first save", lambda: saved() == 1)
    filler = fill(indexes)
    assert add_place(client, 2).status_code == 201
    wait_for("a failed save to be logged", lambda: "saving the indexes failed" in caplog.text)
    time.sleep(0.5)  # a few more ticks that fail
    assert caplog.text.count("saving the indexes failed") == 1  # logged once, not at every tick
    filler.unlink()
    wait_for("the thread to save again", lambda: saved() == 2)
    assert "saving the indexes succeeds again" in caplog.text

    # Shutdown with both disks full and an unsaved index: it completes, the failure logged.
    assert add_place(client, 3).status_code == 201
    fillers = [fill(indexes), fill(disk)]
    closing = threading.Thread(target=client.__exit__, args=(None, None, None))
    closing.start()
    closing.join(60)
    assert not closing.is_alive(), "shutdown on a full disk hung"
    assert caplog.text.count("saving the indexes failed") == 2
    for path in fillers:
        path.unlink()
    client = make_client(store=str(store))  # the record has every place; the stale index file is rebuilt
    shown = client.get("/v1/maps/m").json()
    assert shown["size"] == shown["index_size"] == 3
