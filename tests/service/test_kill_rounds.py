"""Kill rounds: a real `vxp serve` (python -m service) SIGKILLed again and again while three writers upload places
and while a bulk job runs, restarted after each kill. After the last round every acknowledged place is there once,
no place is there that was neither acknowledged nor a job row (no phantom), the job's progress never went back
across a restart, and it finished with exact counts: added + existing + failed == total, added == the places that
record its id.
"""

from __future__ import annotations

import random
import sqlite3
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.service.conftest import npy_bytes
from tests.service.test_durability import BULK_NORTHING, HEADERS, Server, Uploader, all_places
from tests.service.test_jobs import tar_archive

KILLS = 12  # half while only the writers run, half while the job runs too
WRITERS = 3
WRITER_SPACING = 20_000  # writer w uploads seeds w * WRITER_SPACING, +1, ...: northings below BULK_NORTHING
JOB_ROWS = 300
ACKS_PER_ROUND = 3  # uploads acknowledged in a round before its kill, so that every round writes


def job_archive() -> bytes:
    members = {f"j/{i:03d}.npy": npy_bytes(70_000 + i, n=64) for i in range(JOB_ROWS)}
    members["places.csv"] = ("file,northing,easting\n" + "".join(
        f"j/{i:03d}.npy,{BULK_NORTHING + i},0\n" for i in range(JOB_ROWS))).encode()
    return tar_archive(members)


@pytest.mark.slow
def test_kill_rounds_lose_nothing_and_the_job_ends_exact(artifacts: Path, tmp_path: Path) -> None:
    rng = random.Random(34)
    store = tmp_path / "store"
    server = Server(artifacts, store, tmp_path / "server.log")
    acknowledged: dict[int, int] = {}  # place id -> seed
    seeds = [w * WRITER_SPACING for w in range(WRITERS)]
    job_id, seen, kills_during_job, places = None, [0], 0, []
    try:
        server.start()
        httpx.post(f"{server.url}/v1/maps", json={"name": "m", "modality": "cloud"}, headers=HEADERS,
                   timeout=30).raise_for_status()
        for round_ in range(KILLS + 1):
            last = round_ == KILLS
            stop = threading.Event()
            writers = [Uploader(server.url, seeds[w], acknowledged, stop) for w in range(WRITERS)]
            for writer in writers:
                writer.start()
            with httpx.Client(base_url=server.url, headers=HEADERS, timeout=30) as client:
                if round_ == KILLS // 2:  # the job starts: from now on each kill lands while it runs, if it still does
                    response = client.post("/v1/maps/m/places/bulk", files={"archive": ("a.tgz", job_archive())})
                    assert response.status_code == 202, response.text
                    job_id = response.json()["id"]
                before = len(acknowledged)
                deadline = time.monotonic() + 60
                while len(acknowledged) < before + ACKS_PER_ROUND:
                    assert all(w.is_alive() for w in writers) and time.monotonic() < deadline, "uploads stalled"
                    time.sleep(0.01)
                if job_id is not None:  # the job's progress only grows, also across the restarts
                    job = client.get(f"/v1/jobs/{job_id}").json()
                    assert job["processed"] >= seen[-1], f"progress went back: {seen} then {job['processed']}"
                    seen.append(job["processed"])
                    kills_during_job += job["status"] == "running" and not last
            if last:
                stop.set()
            else:
                time.sleep(rng.uniform(0.0, 0.3))
                server.kill()
            for writer in writers:
                writer.join(timeout=60)
                assert not writer.is_alive()
            seeds = [w.next for w in writers]  # an upload the kill cut off is sent again (same seed) next round
            if not last:
                server.start()
        assert kills_during_job >= 3, f"only {kills_during_job} kills landed while the job ran"
        with httpx.Client(base_url=server.url, headers=HEADERS, timeout=30) as client:
            deadline = time.monotonic() + 60
            while (job := client.get(f"/v1/jobs/{job_id}").json())["status"] != "done":
                assert job["status"] in ("queued", "running") and time.monotonic() < deadline, job
                assert job["processed"] >= seen[-1]
                time.sleep(0.05)
            places = all_places(client)
            shown = client.get("/v1/maps/m").json()
    finally:
        server.stop()
    by_id = {p["id"]: p for p in places}
    lost = [pid for pid, seed in acknowledged.items() if by_id.get(pid, {}).get("northing") != seed]
    northings = [p["northing"] for p in places]
    duplicates = len(northings) - len(set(northings))
    phantom = [p for p in places if p["id"] not in acknowledged and p["northing"] < BULK_NORTHING]
    job_rows = [n for n in northings if n >= BULK_NORTHING]
    print(f"kill rounds: {KILLS} kills ({kills_during_job} during the job), {len(acknowledged)} places acknowledged,"
          f" {len(job_rows)} job places, lost {len(lost)}, duplicated {duplicates}, phantom {len(phantom)};"
          f" job starts {job['starts']}, progress seen {seen}")
    assert (len(lost), duplicates, len(phantom)) == (0, 0, 0), (lost, phantom)
    assert len(acknowledged) >= KILLS * ACKS_PER_ROUND
    assert shown["size"] == shown["index_size"] == len(places)
    with sqlite3.connect(store / "vxp.sqlite3") as conn:
        recorded = conn.execute("SELECT COUNT(*) FROM places WHERE job_id = ?", (job_id,)).fetchone()[0]
    assert (job["processed"], job["added"] + job["existing"] + job["failed"]) == (JOB_ROWS, JOB_ROWS)
    assert (job["added"], job["existing"], job["failed"]) == (JOB_ROWS, 0, 0)
    assert job["added"] == recorded == len(job_rows)
    assert job["starts"] >= 2

