"""Bulk upload from tar and zip archives: a job with progress; traversal, links and bombs are refused; every error,
up front or in the job, names its member or manifest line and its cause."""

from __future__ import annotations

import gzip
import io
import stat
import struct
import tarfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.service.conftest import admin, npy_bytes, png_bytes
from tests.service.test_api import make_map


def manifest(rows: list[tuple[str, float, float]]) -> bytes:
    lines = ["file,northing,easting,yaw,tags"]
    lines += [f'{name},{n},{e},0.5,"{{""run"": ""bulk""}}"' for name, n, e in rows]
    return ("\n".join(lines) + "\n").encode()


def zip_archive(members: dict[str, bytes], links: dict[str, str] | None = None,
                compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    """A zip archive; a name ending in / is a directory."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
        for name, target in (links or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16  # how Info-ZIP stores a Unix symlink
            archive.writestr(info, target)
    return buffer.getvalue()


# Where zipfile reads a member's flags, method, CRC and inflated size: its central directory entry.
CENTRAL_FIELDS = {"flags": (8, "<H"), "method": (10, "<H"), "crc": (16, "<I"), "size": (24, "<I")}


def damaged_zip(members: dict[str, bytes], damage: dict[str, dict[str, int]]) -> bytes:
    """An uncompressed zip archive whose central directory declares other fields for some members."""
    archive = bytearray(zip_archive(members, compression=zipfile.ZIP_STORED))
    directory = archive.index(b"PK\x01\x02")
    for name, fields in damage.items():
        entry = archive.index(name.encode(), directory) - 46  # the name follows the entry's 46-byte header
        for field, value in fields.items():
            offset, layout = CENTRAL_FIELDS[field]
            struct.pack_into(layout, archive, entry + offset, value)
    return bytes(archive)


def tar_archive(members: dict[str, bytes], links: dict[str, str] | None = None, mode: str = "w:gz") -> bytes:
    """A tar archive; a name ending in / is a directory."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode=mode) as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            if name.endswith("/"):
                info.type = tarfile.DIRTYPE
            archive.addfile(info, io.BytesIO(data))
        for name, target in (links or {}).items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            archive.addfile(info)
    return buffer.getvalue()


def noise(n: int) -> bytes:
    """Incompressible bytes, which xz keeps as they are: a damaged .tar.xz still opens, and fails while listed."""
    return np.random.default_rng(0).bytes(n)


def truncated(archive: bytes) -> bytes:
    return archive[: len(archive) // 2]


# A gzip member header, then a deflate block of the reserved type 3: what any inflate refuses.
BAD_GZIP_MEMBER = b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff" + b"\xff" * 20


def zeroed(archive: bytes, at: int) -> bytes:
    """The archive with 200 zero bytes written over it from offset `at`."""
    return archive[:at] + bytes(200) + archive[at + 200:]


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


# A member and what its row's error says, under the limits of test_rows_with_bad_files_fail_alone.
BAD_FILES = {
    "big.npy": (b"\0" * 30_000, "archive member 'big.npy' is larger than 20000 bytes (VXP_MAX_BODY_BYTES)"),
    "bad.npy": (b"\x93NUMPY garbage", "bad.npy is not a valid NPY point cloud"),
    "empty.npy": (b"", "empty.npy is empty"),
    "text.bin": (b"not a point cloud", "unrecognised file format"),
    "many.npy": (npy_bytes(0, n=1100), "1100 points exceed the limit of 1000 (VXP_MAX_POINTS)"),
    "image.png": (png_bytes(0), "map 'm' holds cloud places; image.png is PNG, an image"),
    "huge.png": (png_bytes(0, (60, 50)), "huge.png: 60 x 50 pixels exceed the limit of 2000 (VXP_MAX_IMAGE_PIXELS)"),
}

# A zip member, the central directory fields it is given and what its row's error says.
DAMAGED = {
    # declares 1000 bytes, inflates to 30000 (a bomb that lies): read up to its declared size, whose CRC fails
    "liar.npy": (b"\0" * 30_000, {"size": 1000}, "archive member 'liar.npy' could not be read: Bad CRC-32"),
    "crc.npy": (npy_bytes(1), {"crc": 0}, "archive member 'crc.npy' could not be read: Bad CRC-32"),
    "deflate.npy": (b"\xff" * 64, {"method": zipfile.ZIP_DEFLATED},
                    "archive member 'deflate.npy' could not be read: Error -3 while decompressing data"),
    "method.npy": (npy_bytes(3), {"method": 99},
                   "archive member 'method.npy' could not be read: That compression method is not supported"),
}


def with_manifest(members: dict[str, bytes]) -> tuple[dict[str, bytes], list[str]]:
    """The members plus a places.csv with one row for each (line 2 on, in name order), and the names in that order."""
    names = sorted(members)
    return {**members, "places.csv": manifest([(n, float(i), 0.0) for i, n in enumerate(names)])}, names


def check_row_errors(job: dict, names: list[str], expected: dict[str, str]) -> None:
    """One good row added, and each bad one failed with an error giving its line, file and cause."""
    assert (job["status"], job["processed"], job["added"], job["failed"]) == ("done", len(names), 1, len(expected))
    errors = {e["file"]: e for e in job["errors"]}
    assert set(errors) == set(expected)
    for name, words in expected.items():
        assert errors[name]["line"] == names.index(name) + 2 and words in errors[name]["error"], errors[name]


@pytest.mark.parametrize("pack", [zip_archive, tar_archive])
def test_rows_with_bad_files_fail_alone(make_client, pack) -> None:
    client = make_client(max_body_bytes="20000", max_points="1000", max_image_pixels="2000")
    make_map(client, "m", "cloud")
    members, names = with_manifest({"good.npy": npy_bytes(0), **{n: data for n, (data, _) in BAD_FILES.items()}})
    job = wait_done(client, submit(client, pack(members)).json()["id"])
    check_row_errors(job, names, {n: words for n, (_, words) in BAD_FILES.items()})


def test_damaged_zip_members_fail_alone(client) -> None:
    make_map(client, "m", "cloud")
    members, names = with_manifest({"good.npy": npy_bytes(0), **{n: data for n, (data, _, _) in DAMAGED.items()}})
    archive = damaged_zip(members, {n: fields for n, (_, fields, _) in DAMAGED.items()})
    job = wait_done(client, submit(client, archive).json()["id"])
    check_row_errors(job, names, {n: words for n, (_, _, words) in DAMAGED.items()})


@pytest.mark.parametrize("pack", [zip_archive, tar_archive])
def test_directory_entries_are_skipped(client, pack) -> None:
    """Directories are not members, even named to escape the archive: nothing is extracted, so they are harmless."""
    make_map(client, "m", "cloud")
    members = {"clouds/": b"", "../up/": b"", "/abs/": b"", **clouds(2)}
    job = wait_done(client, submit(client, pack(members)).json()["id"])
    assert (job["status"], job["added"], job["failed"]) == ("done", 2, 0), job


def zip_rows(text: str) -> bytes:
    """A zip archive of a.npy, clouds/b.npy and a places.csv of these lines."""
    return zip_archive({"a.npy": npy_bytes(0), "clouds/b.npy": npy_bytes(1), "places.csv": text.encode()})


REFUSED = {
    "path traversal": (lambda: zip_archive({"../evil.npy": npy_bytes(0),
                                            "places.csv": manifest([("../evil.npy", 0, 0)])}),
                       422, "escapes the archive"),
    "absolute path": (lambda: tar_archive({"/etc/x.npy": npy_bytes(0), "places.csv": b"file,northing,easting\n"}),
                      422, "absolute"),
    "symlink": (lambda: tar_archive({"places.csv": manifest([("link", 0, 0)])}, links={"link": "/etc/passwd"}),
                422, "link"),
    "no manifest": (lambda: zip_archive({"a.npy": npy_bytes(0)}), 422, "places.csv"),
    "missing file": (lambda: zip_archive({"places.csv": manifest([("absent.npy", 0, 0)])}), 422, "not in the archive"),
    "bad number": (lambda: zip_rows("file,northing,easting\na.npy,x,1\n"), 422, "line 2: northing 'x' is not a number"),
    "not finite": (lambda: zip_rows("file,northing,easting\na.npy,1,2\na.npy,nan,1\n"),
                   422, "line 3: northing must be a finite number, got nan"),
    "empty number": (lambda: zip_rows("file,northing,easting\na.npy,,1\n"), 422, "line 2: northing is empty"),
    "bad tags": (lambda: zip_rows('file,northing,easting,tags\na.npy,1,2,{"run": \n'),
                 422, "line 2: tags are not JSON"),
    "tags not strings": (lambda: zip_rows('file,northing,easting,tags\na.npy,1,2,"{""run"": 1}"\n'),
                         422, "line 2: tags must be a JSON object of strings"),
    "unknown column": (lambda: zip_rows("file,northing,easting,colour\na.npy,1,2,red\n"),
                       422, "unknown columns ['colour']"),
    "missing column": (lambda: zip_rows("file,northing\na.npy,1\n"), 422, "lacks the columns ['easting']"),
    "column twice": (lambda: zip_rows("file,northing,easting,northing\na.npy,1,2,3\n"),
                     422, "has the columns ['northing'] more than once"),
    "extra field": (lambda: zip_rows("file,northing,easting\na.npy,1,2,3\n"),
                    422, "line 2: the row has more fields than the header has columns"),
    "no file": (lambda: zip_rows("file,northing,easting\n,1,2\n"), 422, "line 2: file is empty"),
    "row escapes": (lambda: zip_rows("file,northing,easting\n../a.npy,1,2\n"),
                    422, "line 2: archive member '../a.npy' escapes the archive"),
    "row names a directory": (lambda: zip_rows("file,northing,easting\nclouds,1,2\n"),
                              422, "line 2: file 'clouds' is a directory"),
    "line after a blank one": (lambda: zip_rows("file,northing,easting\na.npy,1,2\n\nnone.npy,1,2\n"),
                               422, "line 4: file 'none.npy' is not in the archive"),
    "field over the csv limit": (lambda: zip_rows(f"file,northing,easting,tags\na.npy,1,2,{'x' * 200_000}\n"),
                                 422, "places.csv line 2: field larger than field limit"),
    "no rows": (lambda: zip_rows("file,northing,easting\n"), 422, "places.csv has no rows"),
    "manifest not UTF-8": (lambda: zip_archive({"places.csv": b"file,northing,easting\n\xff,1,2\n"}),
                           422, "places.csv is not UTF-8"),
    "manifest damaged": (lambda: damaged_zip({"a.npy": npy_bytes(0), "places.csv": manifest([("a.npy", 0, 0)])},
                                             {"places.csv": {"crc": 0}}),
                         422, "archive member 'places.csv' could not be read: Bad CRC-32"),
    "zip symlink": (lambda: zip_archive({"places.csv": manifest([("link", 0, 0)])}, links={"link": "/etc/passwd"}),
                    422, "archive member 'link' is a link"),
    "member twice": (lambda: zip_archive({"a.npy": npy_bytes(0), "./a.npy": npy_bytes(1),
                                          "places.csv": manifest([("a.npy", 0, 0)])}),
                     422, "archive member 'a.npy' appears twice"),
    "zip truncated": (lambda: truncated(zip_archive(clouds(3))), 422, "the archive is corrupt: File is not a zip file"),
    "tar.gz truncated": (lambda: truncated(tar_archive(clouds(3))), 422, "the archive is corrupt: Compressed file"),
    "tar.gz damaged": (lambda: gzip.compress(tar_archive(clouds(3), mode="w")[:2048]) + BAD_GZIP_MEMBER,
                       422, "the archive is corrupt: Error -3 while decompressing data: invalid block type"),
    "tar.xz damaged": (lambda: zeroed(tar_archive({**clouds(1), "noise.npy": noise(100_000)}, mode="w:xz"), 50_000),
                       422, "the archive is corrupt: Corrupt input data"),
    "zip encrypted": (lambda: damaged_zip({"a.npy": npy_bytes(0), "places.csv": manifest([("a.npy", 0, 0)])},
                                          {"a.npy": {"flags": 1}}),
                      422, "archive member 'a.npy' is encrypted"),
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


def test_manifest_over_its_limit_is_refused(client, monkeypatch) -> None:
    monkeypatch.setattr("service.archives.MAX_MANIFEST_BYTES", 100)
    make_map(client, "m", "cloud")
    response = submit(client, zip_archive(clouds(5)))
    assert response.status_code == 413, response.text
    assert response.json()["error"] == "archive member 'places.csv' is larger than 100 bytes (the limit for places.csv)"


def other_model(_: Path, store) -> None:
    """The map is recorded as filled by another model, as after a restart with other artifacts."""
    with store._write() as conn:
        conn.execute("UPDATE maps SET model_hash = ?", ("0" * 64,))


# What changes between a job's acceptance and its start, the settings it starts under, and the job's error.
AFTER_ACCEPTANCE = {
    "zip truncated": (zip_archive, lambda path, _: path.write_bytes(truncated(path.read_bytes())), {},
                      "the archive is corrupt: File is not a zip file"),
    "tar.gz truncated": (tar_archive, lambda path, _: path.write_bytes(truncated(path.read_bytes())), {},
                         "the archive is corrupt: Compressed file ended before the end-of-stream marker was reached"),
    "member gone": (zip_archive, lambda path, _: path.write_bytes(zip_archive(
                        {n: d for n, d in clouds(3).items() if n != "clouds/001.npy"})), {},
                    "places.csv line 3: file 'clouds/001.npy' is not in the archive"),
    "not an archive": (zip_archive, lambda path, _: path.write_bytes(b"not an archive" * 100), {},
                       "the bulk upload is not a zip or tar archive"),
    "limit lowered": (zip_archive, lambda path, _: None, {"max_archive_members": "3"},
                      "the archive has more than 3 members (VXP_MAX_ARCHIVE_MEMBERS)"),
    "other model": (zip_archive, other_model, {}, "map 'm' was filled by model 000000000000"),
}


@pytest.mark.parametrize("case", sorted(AFTER_ACCEPTANCE))
def test_job_fails_with_the_cause_when_its_archive_no_longer_passes(make_client, case: str) -> None:
    pack, change, settings, words = AFTER_ACCEPTANCE[case]
    client = make_client()
    make_map(client, "m", "cloud")
    client.app.state.jobs.stop()  # the job is recorded but runs only at the next start
    response = submit(client, pack(clouds(3)))
    assert response.status_code == 202, response.text
    store = client.app.state.retrieval.store
    change(Path(store.get_job(response.json()["id"]).archive), store)
    client.__exit__(None, None, None)
    again = make_client(**settings)
    job = wait_done(again, response.json()["id"])
    assert job["status"] == "failed" and job["processed"] == 0, job
    (error,) = job["errors"]
    assert (error["line"], error["file"]) == (0, "") and words in error["error"], error
    assert list((again.app.state.settings.store / "uploads").iterdir()) == []  # a failed job's archive is removed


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
