"""Bulk jobs as an admin sees them: listed newest first (filtered, paginated), cancelled (queued at once, running
before its next row, its places kept), their counts exact across a restart, a map's deletion ending them 'map
deleted', and a job that stops the service on every start ending failed with the cause."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import pytest

from service.retrieval import Retrieval
from service.store import Store
from tests.service.conftest import ADMIN, READER, admin, npy_bytes
from tests.service.test_api import make_map
from tests.service.test_jobs import clouds, submit, tar_archive

FINISHED = ("done", "failed", "cancelled", "map deleted")


class Gate:
    """Holds a job's row number `at` (0-based, counting this process's rows) inside Retrieval.add_place until
    released; `reached` is set when the row gets there."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, at: int) -> None:
        self.at, self.rows = at, 0
        self.reached, self.release = threading.Event(), threading.Event()
        original = Retrieval.add_place

        def add_place(retrieval, *args, **kwargs):
            if kwargs.get("job") is not None:
                row, self.rows = self.rows, self.rows + 1
                if row == self.at:
                    self.reached.set()
                    assert self.release.wait(60), "the test never released the gate"
            return original(retrieval, *args, **kwargs)

        monkeypatch.setattr(Retrieval, "add_place", add_place)

    def wait(self) -> None:
        assert self.reached.wait(60), "the job never reached the gated row"


def wait_finished(client, job_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while (job := client.get(f"/v1/jobs/{job_id}", headers=admin()).json())["status"] not in FINISHED:
        assert time.monotonic() < deadline, job
        time.sleep(0.02)
    return job


def job_places(store: Path, job_id: str) -> int:
    with sqlite3.connect(store / "vxp.sqlite3") as conn:
        return conn.execute("SELECT COUNT(*) FROM places WHERE job_id = ?", (job_id,)).fetchone()[0]


def archives(store: Path) -> list[str]:
    return sorted(path.name for path in (store / "uploads").iterdir())


def test_jobs_are_listed_newest_first_filtered_and_paginated(make_client, tmp_path: Path) -> None:
    client = make_client(read_token=READER)
    make_map(client, "a", "cloud")
    make_map(client, "b", "cloud")
    ids = []
    for name, n in (("a", 2), ("b", 3), ("a", 4)):
        ids.append(submit(client, tar_archive(clouds(n)), name).json()["id"])
        wait_finished(client, ids[-1])
    listed = client.get("/v1/jobs", headers=admin()).json()
    assert [job["id"] for job in listed["jobs"]] == ids[::-1] and listed["total"] == 3
    assert [job["total"] for job in listed["jobs"]] == [4, 3, 2]
    of_a = client.get("/v1/jobs", params={"map": "a"}, headers=admin()).json()
    assert [job["id"] for job in of_a["jobs"]] == [ids[2], ids[0]] and of_a["total"] == 2
    page = client.get("/v1/jobs", params={"offset": 1, "limit": 1}, headers=admin()).json()
    assert ([job["id"] for job in page["jobs"]], page["total"], page["offset"], page["limit"]) == ([ids[1]], 3, 1, 1)
    assert client.get("/v1/jobs", params={"status": "done"}, headers=admin()).json()["total"] == 3
    assert client.get("/v1/jobs", params={"status": ["queued", "failed"]}, headers=admin()).json()["total"] == 0
    bad = client.get("/v1/jobs", params={"status": "finished"}, headers=admin())
    assert bad.status_code == 422 and "status" in bad.json()["error"]
    # Listing and cancelling are admin operations; one job stays readable with the read token.
    assert client.get("/v1/jobs").status_code == 401
    assert client.get("/v1/jobs", headers={"Authorization": f"Bearer {READER}"}).status_code == 403
    assert client.post(f"/v1/jobs/{ids[0]}/cancel", headers={"Authorization": f"Bearer {READER}"}).status_code == 403
    assert client.get(f"/v1/jobs/{ids[0]}", headers={"Authorization": f"Bearer {READER}"}).status_code == 200


def test_a_queued_job_is_cancelled_at_once_and_a_running_one_before_its_next_row(
        make_client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    gate = Gate(monkeypatch, at=3)
    client = make_client()
    store = tmp_path / "store"
    make_map(client, "m", "cloud")
    running = submit(client, tar_archive(clouds(8))).json()["id"]
    gate.wait()  # the first job is inside its fourth row
    queued = submit(client, tar_archive({"c.npy": npy_bytes(7), "places.csv": b"file,northing,easting\nc.npy,1,2\n"}))
    queued = queued.json()["id"]
    answer = client.post(f"/v1/jobs/{queued}/cancel", headers=admin())
    assert answer.status_code == 200, answer.text
    assert (answer.json()["status"], answer.json()["processed"]) == ("cancelled", 0)
    assert archives(store) == [f"{running}.archive"]  # the queued job's archive is deleted at once
    answer = client.post(f"/v1/jobs/{running}/cancel", headers=admin())
    assert answer.json()["status"] == "cancelled" and answer.json()["finished_at"] is not None
    gate.release.set()
    deadline = time.monotonic() + 30
    while archives(store):  # the worker deletes the running job's archive when it stops
        assert time.monotonic() < deadline, archives(store)
        time.sleep(0.02)
    job = client.get(f"/v1/jobs/{running}").json()
    # The row in flight when it was cancelled finished; no row after it ran; the places it added stay.
    assert (job["status"], job["processed"], job["added"], job["existing"], job["failed"]) == ("cancelled", 4, 4, 0, 0)
    assert client.get("/v1/maps/m").json()["size"] == 4 == job_places(store, running)
    assert client.get(f"/v1/jobs/{queued}").json()["processed"] == 0
    again = client.post(f"/v1/jobs/{running}/cancel", headers=admin())
    assert again.status_code == 409 and "has ended already (cancelled)" in again.json()["error"]
    assert client.post("/v1/jobs/nope/cancel", headers=admin()).status_code == 404
    assert client.post(f"/v1/jobs/{running}/cancel").status_code == 401


def test_a_job_whose_map_is_deleted_ends_map_deleted_and_stays_readable(
        make_client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    gate = Gate(monkeypatch, at=2)
    client = make_client()
    make_map(client, "m", "cloud")
    job_id = submit(client, tar_archive(clouds(6))).json()["id"]
    gate.wait()
    assert client.delete("/v1/maps/m", headers=admin()).status_code == 204
    gate.release.set()
    job = wait_finished(client, job_id)
    assert (job["status"], job["map"]) == ("map deleted", "m")
    deadline = time.monotonic() + 30
    while archives(tmp_path / "store"):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    listed = client.get("/v1/jobs", params={"map": "m", "status": "map deleted"}, headers=admin()).json()
    assert [j["id"] for j in listed["jobs"]] == [job_id]


def test_counts_are_exact_and_never_go_back_across_a_restart(
        make_client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A job with rows already in the map and rows that fail, stopped mid-run and resumed: processed only grows,
    added is the places recorded with its id, and added + existing + failed == total."""
    store = tmp_path / "store"
    members = clouds(30)
    members["bad.npy"] = b"\x93NUMPY garbage"
    rows = members.pop("places.csv").decode().splitlines()
    rows += [f"bad.npy,{900 + i},0,0.5,{{}}" for i in range(5)]
    members["places.csv"] = ("\n".join(rows) + "\n").encode()
    client = make_client()
    make_map(client, "m", "cloud")
    first = submit(client, tar_archive({**clouds(8)}))  # 8 of the 30 places are in the map before the job
    wait_finished(client, first.json()["id"])
    gate = Gate(monkeypatch, at=20)  # the first job took rows 0-7: this is the second job's 13th row
    job_id = submit(client, tar_archive(members)).json()["id"]
    gate.wait()
    before = client.get(f"/v1/jobs/{job_id}").json()
    closing = threading.Thread(target=client.__exit__, args=(None, None, None))
    closing.start()  # the service stops; the row in flight finishes, the job stops before the next one
    time.sleep(0.2)
    gate.release.set()
    closing.join(60)
    with sqlite3.connect(store / "vxp.sqlite3") as conn:
        status, stopped_at = conn.execute("SELECT status, processed FROM jobs WHERE id = ?", (job_id,)).fetchone()
    assert status == "running" and stopped_at >= before["processed"] > 0
    client = make_client()
    seen = [stopped_at]
    while (job := client.get(f"/v1/jobs/{job_id}").json())["status"] not in FINISHED:
        seen.append(job["processed"])
        time.sleep(0.005)
    seen.append(job["processed"])
    assert seen == sorted(seen), f"progress went back: {seen}"
    assert (job["status"], job["starts"], job["processed"], job["total"]) == ("done", 2, 35, 35)
    assert (job["added"], job["existing"], job["failed"]) == (22, 8, 5)
    assert job["added"] == job_places(store, job_id)
    assert [e["file"] for e in job["errors"]] == ["bad.npy"] * 5  # each failing row once
    assert client.get("/v1/maps/m").json()["size"] == 30


def test_a_job_that_raises_fails_with_the_cause_and_keeps_its_count(
        make_client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    original = Retrieval.add_place
    calls = []

    def add_place(retrieval, *args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise RuntimeError("a bug on this row")
        return original(retrieval, *args, **kwargs)

    monkeypatch.setattr(Retrieval, "add_place", add_place)
    client = make_client()
    make_map(client, "m", "cloud")
    job = wait_finished(client, submit(client, tar_archive(clouds(6))).json()["id"])
    assert (job["status"], job["processed"], job["added"]) == ("failed", 3, 3)
    assert job["errors"][-1]["line"] == 0
    assert job["errors"][-1]["error"] == "internal error while processing the archive: RuntimeError: a bug on this row"
    assert job_places(tmp_path / "store", job["id"]) == 3


def test_a_job_that_stops_the_service_on_every_start_ends_failed(make_client, tmp_path: Path) -> None:
    """What a service killed on each start of a job leaves (starts that never got to record progress): at the next
    start past VXP_JOB_MAX_STALLED_STARTS the job ends failed, naming the row, and does not run."""
    client = make_client(job_max_stalled_starts="2")
    make_map(client, "m", "cloud")
    job_id = submit(client, tar_archive(clouds(5))).json()["id"]
    assert wait_finished(client, job_id)["status"] == "done"
    client.__exit__(None, None, None)
    store = tmp_path / "store"
    record = Store(store)
    try:  # as a job left at row 2 by two starts that died: the record of a killed process
        record.get_job(job_id)
        with sqlite3.connect(store / "vxp.sqlite3") as conn:
            conn.execute("UPDATE jobs SET status = 'running', processed = 2, added = 2, finished_at = NULL,"
                         " stalled_starts = 0 WHERE id = ?", (job_id,))
        for _ in range(2):
            assert record.start_job(job_id) is not None
    finally:
        record.close()
    (store / "uploads" / f"{job_id}.archive").write_bytes(tar_archive(clouds(5)))
    client = make_client(job_max_stalled_starts="2")
    job = wait_finished(client, job_id)
    assert (job["status"], job["processed"], job["starts"]) == ("failed", 2, 4)
    assert job["errors"][-1]["error"] == ("the service stopped on each of the job's last 2 starts before row 3 of 5"
                                          " was done (killed or crashed while processing it); the job was not"
                                          " started again")
    assert archives(store) == []


def test_progress_clears_the_stalled_starts(make_client, tmp_path: Path) -> None:
    client = make_client(job_max_stalled_starts="1")
    make_map(client, "m", "cloud")
    job_id = submit(client, tar_archive(clouds(3))).json()["id"]
    assert wait_finished(client, job_id)["status"] == "done"
    with sqlite3.connect(tmp_path / "store" / "vxp.sqlite3") as conn:
        assert conn.execute("SELECT stalled_starts FROM jobs WHERE id = ?", (job_id,)).fetchone()[0] == 0


def test_the_admin_token_is_needed_to_list(make_client) -> None:
    client = make_client()
    assert client.get("/v1/jobs", headers={"Authorization": "Bearer wrong"}).status_code == 403
    assert client.get("/v1/jobs", headers={"Authorization": f"Bearer {ADMIN}"}).json() == {
        "jobs": [], "total": 0, "offset": 0, "limit": 100}
