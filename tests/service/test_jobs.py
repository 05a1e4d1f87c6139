"""Bulk upload from tar and zip archives: a job with progress; traversal, links and bombs are refused."""

from __future__ import annotations

import io
import tarfile
import time
import zipfile

import pytest

from tests.service.conftest import admin, npy_bytes, png_bytes
from tests.service.test_api import make_map


def manifest(rows: list[tuple[str, float, float]]) -> bytes:
    lines = ["file,northing,easting,yaw,tags"]
    lines += [f'{name},{n},{e},0.5,"{{""run"": ""bulk""}}"' for name, n, e in rows]
    return ("\n".join(lines) + "\n").encode()


def zip_archive(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def tar_archive(members: dict[str, bytes], links: dict[str, str] | None = None) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
        for name, target in (links or {}).items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            archive.addfile(info)
    return buffer.getvalue()


def clouds(n: int) -> dict[str, bytes]:
    members = {f"clouds/{i:03d}.npy": npy_bytes(100 + i) for i in range(n)}
    members["places.csv"] = manifest([(name, float(i), 0.0) for i, name in enumerate(sorted(members))])
    return members


def submit(client, archive: bytes, name: str = "m"):
    return client.post(f"/v1/maps/{name}/places/bulk", files={"archive": ("a", archive)}, headers=admin())


def wait_done(client, job_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("done", "failed"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


@pytest.mark.parametrize("pack", [zip_archive, tar_archive])
def test_bulk_upload_adds_every_row_once(client, pack) -> None:
    make_map(client, "m", "cloud")
    response = submit(client, pack(clouds(12)))
    assert response.status_code == 202, response.text
    job = wait_done(client, response.json()["id"])
    assert (job["status"], job["total"], job["processed"], job["added"], job["failed"]) == ("done", 12, 12, 12, 0)
    assert client.get("/v1/maps/m").json()["size"] == 12
    place = client.get("/v1/maps/m/places", params={"limit": 1}).json()["places"][0]
    assert place["tags"] == {"run": "bulk"} and place["yaw"] == 0.5
    again = wait_done(client, submit(client, pack(clouds(12))).json()["id"])
    assert (again["added"], again["existing"]) == (0, 12)
    assert client.get("/v1/maps/m").json()["size"] == 12


def test_rows_with_bad_files_fail_alone(client) -> None:
    make_map(client, "m", "cloud")
    members = clouds(3)
    members["clouds/bad.npy"] = b"\x93NUMPY garbage"
    members["clouds/image.png"] = png_bytes(0)
    members["places.csv"] = manifest([(n, float(i), 0.0) for i, n in enumerate(sorted(members) [:-1])])
    job = wait_done(client, submit(client, zip_archive(members)).json()["id"])
    assert (job["added"], job["failed"]) == (3, 2)
    assert {e["file"] for e in job["errors"]} == {"clouds/bad.npy", "clouds/image.png"}
    assert all(e["error"] for e in job["errors"])


REFUSED = {
    "path traversal": (lambda: zip_archive({"../evil.npy": npy_bytes(0), "places.csv": manifest([("../evil.npy", 0, 0)])}),
                       422, "escapes the archive"),
    "absolute path": (lambda: tar_archive({"/etc/x.npy": npy_bytes(0), "places.csv": b"file,northing,easting\n"}),
                      422, "absolute"),
    "symlink": (lambda: tar_archive({"places.csv": manifest([("link", 0, 0)])}, links={"link": "/etc/passwd"}),
                422, "link"),
    "no manifest": (lambda: zip_archive({"a.npy": npy_bytes(0)}), 422, "places.csv"),
    "missing file": (lambda: zip_archive({"places.csv": manifest([("absent.npy", 0, 0)])}), 422, "not in the archive"),
    "bad number": (lambda: zip_archive({"a.npy": npy_bytes(0), "places.csv": b"file,northing,easting\na.npy,x,1\n"}),
                   422, "line 2"),
    "not an archive": (lambda: b"just some bytes, not an archive" * 40, 415, "zip or tar"),
    "too many members": (lambda: zip_archive({f"{i}.npy": b"x" for i in range(30)}), 413, "VXP_MAX_ARCHIVE_MEMBERS"),
    "unpacked bomb": (lambda: zip_archive({"big.npy": b"\0" * 3_000_000, "places.csv": manifest([("big.npy", 0, 0)])}),
                      413, "VXP_MAX_UNPACKED_BYTES"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_bad_archives_are_refused_up_front(make_client, case: str) -> None:
    client = make_client(max_archive_members="20", max_unpacked_bytes="2000000")
    make_map(client, "m", "cloud")
    make_archive, status, words = REFUSED[case]
    response = submit(client, make_archive())
    assert response.status_code == status, response.text
    assert words in response.json()["error"]
    assert list((client.app.state.settings.store / "uploads").iterdir()) == []  # nothing left behind


def test_unknown_job_is_404(client) -> None:
    assert client.get("/v1/jobs/nope").status_code == 404


def test_seed_archive_fills_its_map_on_first_start_only(make_client, tmp_path) -> None:
    archive = tmp_path / "seed.zip"
    archive.write_bytes(zip_archive(clouds(5)))
    client = make_client(seed_archive=str(archive), seed_map="demo")
    deadline = time.monotonic() + 60
    while client.get("/v1/maps/demo").json().get("size") != 5:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    client.__exit__(None, None, None)
    again = make_client(seed_archive=str(archive), seed_map="demo")  # same store: not seeded twice
    assert again.get("/v1/maps/demo").json()["size"] == 5
    jobs = again.app.state.retrieval.store._conn().execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
    assert jobs == 1  # dedup would hide a second fill; the job count does not
