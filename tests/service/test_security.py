"""Authorisation, limits and malformed input: every refusal is a 4xx with a JSON error naming the problem."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from tests.service import test_georef
from tests.service.conftest import ADMIN, READER, admin, cloud_array, npy_bytes
from tests.service.formats_util import las_bytes, npy_of
from tests.service.test_api import add, make_map
from tests.service.test_jobs import clouds, tar_archive


def test_writes_need_the_admin_token(client) -> None:
    body = {"name": "m", "modality": "cloud"}
    missing = client.post("/v1/maps", json=body)
    assert missing.status_code == 401 and "Bearer" in missing.json()["error"]
    wrong = client.post("/v1/maps", json=body, headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 403 and "not the admin token" in wrong.json()["error"]
    assert client.post("/v1/maps", json=body, headers={"Authorization": f"Basic {ADMIN}"}).status_code == 401
    assert client.post("/v1/maps", json=body, headers=admin()).status_code == 201
    assert client.delete("/v1/maps/m").status_code == 401
    assert client.get("/v1/maps/m").status_code == 200  # reads are open without a read token


def test_without_an_admin_token_writes_say_how_to_set_one(make_client) -> None:
    client = make_client(admin_token=None)
    response = client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=admin())
    assert response.status_code == 403 and "VXP_ADMIN_TOKEN" in response.json()["error"]


def test_read_token_guards_queries(make_client) -> None:
    client = make_client(read_token=READER)
    make_map(client, "m", "cloud")
    assert client.get("/v1/maps").status_code == 401
    assert client.get("/v1/maps", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert client.get("/v1/maps", headers={"Authorization": f"Bearer {READER}"}).status_code == 200
    assert client.get("/v1/maps", headers=admin()).status_code == 200
    assert client.post("/v1/maps", json={"name": "n", "modality": "cloud"},
                       headers={"Authorization": f"Bearer {READER}"}).status_code == 403
    assert client.get("/v1/health").status_code == 200


def test_body_size_limit_is_413(make_client) -> None:
    client = make_client(max_body_bytes="2000")
    make_map(client, "m", "cloud")
    response = add(client, "m", npy_bytes(0, n=500), 0.0, 0.0)  # 8 kB
    assert response.status_code == 413 and "VXP_MAX_BODY_BYTES" in response.json()["error"]


# An archive of each kind, larger than the body limit below (2000 bytes) and smaller than the archive limit (60 kB).
ARCHIVES = {
    "bulk": lambda: tar_archive(clouds(3), mode="w"),
    "georeferenced": lambda: tar_archive({"tiles/a.las": test_georef.las_bytes(test_georef.ground(
        test_georef.E0, test_georef.E0 + 20, seed=0)[::10]), "trajectory.csv": test_georef.TRAJECTORY}, mode="w"),
}


@pytest.mark.parametrize("route", sorted(ARCHIVES))
def test_every_archive_route_takes_a_body_up_to_the_archive_limit(make_client, route: str) -> None:
    """The routes that take an archive get VXP_MAX_ARCHIVE_BYTES, not VXP_MAX_BODY_BYTES (a tar of LAS tiles is far
    larger than one file); above it, 413. The spec names the limit on each of them."""
    client = make_client(max_body_bytes="2000", max_archive_bytes="60000")
    make_map(client, "m", "cloud")
    archive = ARCHIVES[route]()
    assert 2000 < len(archive) < 60_000
    url = f"/v1/maps/m/places/{route}"
    accepted = client.post(url, files={"archive": ("a.tar", archive)}, headers=admin())
    assert accepted.status_code == 202, accepted.text
    refused = client.post(url, files={"archive": ("a.tar", archive + b"\0" * 60_000)}, headers=admin())
    assert refused.status_code == 413, refused.text
    assert refused.json()["error"] == "the request body is larger than 60000 bytes (VXP_MAX_ARCHIVE_BYTES)"
    operation = client.get("/openapi.json").json()["paths"][f"/v1/maps/{{name}}/places/{route}"]["post"]
    assert "VXP_MAX_ARCHIVE_BYTES" in operation["description"]


def test_point_and_pixel_limits_are_413(make_client) -> None:
    client = make_client(max_points="100", max_image_pixels="100")
    response = client.post("/v1/encode", files={"file": ("c.npy", npy_bytes(0, n=200))})
    assert response.status_code == 413 and "VXP_MAX_POINTS" in response.json()["error"]
    buffer = io.BytesIO()
    Image.new("RGB", (20, 20)).save(buffer, format="PNG")
    response = client.post("/v1/encode", files={"file": ("i.png", buffer.getvalue())})
    assert response.status_code == 413 and "VXP_MAX_IMAGE_PIXELS" in response.json()["error"]


def _lying_las() -> bytes:
    data = bytearray(las_bytes(cloud_array(0, n=30)))
    data[107:111] = (10_000).to_bytes(4, "little")
    return bytes(data)


def _nan_cloud() -> bytes:
    points = cloud_array(0, n=30)
    points[0, 0] = np.nan
    return npy_of(points)


MALFORMED = {
    "truncated LAS": (lambda: las_bytes(cloud_array(0, n=30))[:-50], 422, "LAS"),
    "lying LAS header": (_lying_las, 422, "LAS"),
    "wrong magic": (lambda: b"LASX" + b"\x00" * 101, 415, "unrecognised file format"),
    "empty cloud": (lambda: npy_of(np.zeros((0, 4), np.float32)), 422, "empty"),
    "NaN coordinates": (_nan_cloud, 422, "NaN"),
    "random bytes as an image": (lambda: b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4, 422, "could not be decoded"),
    "empty file": (lambda: b"", 422, "empty"),
    "cloud outside the range": (lambda: npy_of(np.full((10, 3), -100.0, np.float32) - np.arange(10.0)[:, None]), 422,
                                "inside the encoder's range"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_are_4xx_with_a_named_problem(client, case: str) -> None:
    make_map(client, "m", "cloud")
    make_data, status, words = MALFORMED[case]
    for response in (client.post("/v1/encode", files={"file": ("f", make_data())}),
                     client.post("/v1/maps/m/query", files={"file": ("f", make_data())}),
                     add(client, "m", make_data(), 0.0, 0.0)):
        assert response.status_code == status, response.text
        assert words in response.json()["error"]


def test_bad_requests_are_4xx_json(client) -> None:
    make_map(client, "m", "cloud")
    add(client, "m", npy_bytes(0), 0.0, 0.0)
    wrong_length = client.post("/v1/maps/m/query/descriptor", json={"descriptor": [0.0] * 3})
    assert wrong_length.status_code == 422 and "has 3 values" in wrong_length.json()["error"]
    unknown = client.post("/v1/maps/nowhere/query/descriptor", json={"descriptor": [0.0] * 16})
    assert unknown.status_code == 404 and "'nowhere' does not exist" in unknown.json()["error"]
    bad_k = client.post("/v1/maps/m/query", files={"file": ("f", npy_bytes(0))}, data={"k": 101})
    assert bad_k.status_code == 422 and "k" in bad_k.json()["error"]
    nan_pose = add(client, "m", npy_bytes(1), float("nan"), 0.0)
    assert nan_pose.status_code == 422 and "northing" in nan_pose.json()["error"]
    bad_tags = add(client, "m", npy_bytes(1), 0.0, 0.0, tags="[1, 2]")
    assert bad_tags.status_code == 422 and "JSON object" in bad_tags.json()["error"]
    deep_tags = add(client, "m", npy_bytes(1), 0.0, 0.0, tags="[" * 100_000)
    assert deep_tags.status_code == 422 and "tags" in deep_tags.json()["error"]
    no_file = client.post("/v1/maps/m/places", data={"northing": 0, "easting": 0}, headers=admin())
    assert no_file.status_code == 422 and "file" in no_file.json()["error"]
    bad_name = client.post("/v1/maps", json={"name": "../x", "modality": "cloud"}, headers=admin())
    assert bad_name.status_code == 422 and "name" in bad_name.json()["error"]
    not_json = client.post("/v1/maps", content=b"{nope", headers={**admin(), "Content-Type": "application/json"})
    assert not_json.status_code == 422
    assert client.get("/v1/nothing").json() == {"error": "Not Found"}
    other_model = client.post("/v1/maps/m/query/descriptor", json={"descriptor": [0.0] * 16, "model_hash": "ab" * 32})
    assert other_model.status_code == 409


def test_unexpected_errors_are_json_500_without_a_traceback(client, monkeypatch) -> None:
    service = client.app.state.retrieval

    def broken(*_args, **_kwargs):
        raise RuntimeError("a bug, not bad input")

    monkeypatch.setattr(service.store, "list_maps", broken)
    response = client.get("/v1/maps")
    assert response.status_code == 500
    assert response.json() == {"error": "internal error; see the server log"}
    assert "Traceback" not in response.text


def test_map_filled_by_another_model_is_refused(client) -> None:
    make_map(client, "m", "cloud")
    service = client.app.state.retrieval
    record = service.get_map("m")
    with service.store._write() as conn:  # as if the artifacts had been replaced since the map was filled
        conn.execute("UPDATE maps SET model_hash = ? WHERE id = ?", ("0" * 64, record.id))
    response = add(client, "m", npy_bytes(0), 0.0, 0.0)
    assert response.status_code == 409 and "filled by model" in response.json()["error"]
    assert client.get("/v1/maps/m").json()["comparable"] is False
    assert json.loads(client.post("/v1/maps/m/query", files={"file": ("q", npy_bytes(0))}).text)["error"]


def test_streamed_body_over_the_limit_is_413(make_client) -> None:
    client = make_client(max_body_bytes="2000")

    def chunks():  # no Content-Length: the limit is enforced while the body streams in
        yield b"--x\r\nContent-Disposition: form-data; name=\"file\"; filename=\"c.bin\"\r\n\r\n"
        for _ in range(10):
            yield b"\0" * 1000

    response = client.post("/v1/encode", content=chunks(), headers={"Content-Type": "multipart/form-data; boundary=x"})
    assert response.status_code == 413 and "VXP_MAX_BODY_BYTES" in response.json()["error"]
