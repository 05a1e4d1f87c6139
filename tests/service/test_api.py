"""The HTTP API over a fresh store: maps, places, encode, queries in every modality pair, jobs-free paths."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from tests.service.conftest import DIM, admin, npy_bytes, png_bytes, wait_ready


def add(client, map_name: str, data: bytes, northing: float, easting: float, **form):
    files = {"file": ("upload", data)}
    return client.post(f"/v1/maps/{map_name}/places", files=files,
                       data={"northing": northing, "easting": easting, **form}, headers=admin())


def make_map(client, name: str, modality: str, kind: str = "exact") -> dict:
    response = client.post("/v1/maps", json={"name": name, "modality": modality, "index_kind": kind}, headers=admin())
    assert response.status_code == 201, response.text
    return response.json()


def test_health_and_ready(client) -> None:
    assert client.get("/v1/health").json() == {"status": "ok"}
    ready = client.get("/v1/ready").json()
    assert ready["ready"] is True and ready["descriptor_dim"] == DIM and len(ready["model_hash"]) == 64
    assert ready["method"] == "vxp"  # the test artifacts' manifest is format 1, VXP's


def test_map_lifecycle(client) -> None:
    created = make_map(client, "town", "cloud", "hnsw")
    assert (created["size"], created["index_kind"], created["comparable"]) == (0, "hnsw", True)
    assert client.post("/v1/maps", json={"name": "town", "modality": "image"}, headers=admin()).status_code == 409
    assert [m["name"] for m in client.get("/v1/maps").json()["maps"]] == ["town"]
    assert client.delete("/v1/maps/town", headers=admin()).status_code == 204
    assert client.get("/v1/maps/town").status_code == 404


def test_add_place_is_durable_and_deduplicated(client) -> None:
    make_map(client, "clouds", "cloud")
    first = add(client, "clouds", npy_bytes(1), 10.0, 20.0, yaw=0.5, height=3.0, tags='{"run": "a"}')
    assert first.status_code == 201, first.text
    place = first.json()
    assert (place["northing"], place["easting"], place["yaw"], place["tags"]) == (10.0, 20.0, 0.5, {"run": "a"})
    again = add(client, "clouds", npy_bytes(1), 10.0, 20.0, yaw=0.5, height=3.0)
    assert again.status_code == 200 and again.json()["id"] == place["id"]
    moved = add(client, "clouds", npy_bytes(1), 11.0, 20.0, yaw=0.5, height=3.0)
    assert moved.status_code == 201 and moved.json()["id"] != place["id"]  # same file, other pose: a new place
    shown = client.get("/v1/maps/clouds").json()
    assert (shown["size"], shown["index_size"]) == (2, 2)
    assert client.get(f"/v1/maps/clouds/places/{place['id']}").json() == place
    listed = client.get("/v1/maps/clouds/places", params={"limit": 1}).json()
    assert listed["total"] == 2 and [p["id"] for p in listed["places"]] == [place["id"]]


def test_delete_place_removes_it_from_queries(client) -> None:
    make_map(client, "clouds", "cloud")
    ids = [add(client, "clouds", npy_bytes(i), i, 0).json()["id"] for i in range(3)]
    assert client.delete(f"/v1/maps/clouds/places/{ids[1]}", headers=admin()).status_code == 204
    result = client.post("/v1/maps/clouds/query", files={"file": ("q", npy_bytes(1))}, data={"k": 3}).json()
    assert sorted(r["place"]["id"] for r in result["results"]) == [ids[0], ids[2]]
    assert client.get(f"/v1/maps/clouds/places/{ids[1]}").status_code == 404


def test_query_every_modality_pair(client) -> None:
    make_map(client, "clouds", "cloud")
    make_map(client, "images", "image")
    for i in range(4):
        assert add(client, "clouds", npy_bytes(i), i * 10.0, 0.0).status_code == 201
        assert add(client, "images", png_bytes(i), i * 10.0, 0.0).status_code == 201
    for map_name, data, modality in [("clouds", npy_bytes(2), "cloud"), ("images", png_bytes(2), "image"),
                                     ("clouds", png_bytes(2), "image"), ("images", npy_bytes(2), "cloud")]:
        response = client.post(f"/v1/maps/{map_name}/query", files={"file": ("q", data)}, data={"k": 4})
        assert response.status_code == 200, response.text
        body = response.json()
        assert body["query_modality"] == modality and len(body["results"]) == 4
        distances = [r["distance"] for r in body["results"]]
        assert distances == sorted(distances)
    same = client.post("/v1/maps/clouds/query", files={"file": ("q", npy_bytes(2))}, data={"k": 1}).json()
    assert same["results"][0]["place"]["northing"] == 20.0 and same["results"][0]["distance"] < 1e-5


def test_encode_and_descriptor_query_agree_with_file_query(client) -> None:
    make_map(client, "clouds", "cloud")
    for i in range(5):
        add(client, "clouds", npy_bytes(i), float(i), 0.0)
    encoded = client.post("/v1/encode", files={"file": ("q.npy", npy_bytes(3))}).json()
    assert encoded["modality"] == "cloud" and encoded["dim"] == DIM and len(encoded["descriptor"]) == DIM
    by_file = client.post("/v1/maps/clouds/query", files={"file": ("q", npy_bytes(3))}, data={"k": 5}).json()
    by_descriptor = client.post("/v1/maps/clouds/query/descriptor",
                                json={"descriptor": encoded["descriptor"], "k": 5}).json()
    assert [r["place"]["id"] for r in by_file["results"]] == [r["place"]["id"] for r in by_descriptor["results"]]
    np.testing.assert_allclose([r["distance"] for r in by_file["results"]],
                               [r["distance"] for r in by_descriptor["results"]], atol=1e-5)


def test_prior_restricts_the_answer(client) -> None:
    make_map(client, "clouds", "cloud", "hnsw")
    for i in range(6):
        add(client, "clouds", npy_bytes(i), i * 100.0, 0.0)
    near = client.post("/v1/maps/clouds/query", files={"file": ("q", npy_bytes(0))},
                       data={"k": 10, "prior_northing": 400.0, "prior_easting": 0.0, "prior_radius": 150.0}).json()
    assert sorted(r["place"]["northing"] for r in near["results"]) == [300.0, 400.0, 500.0]
    partial = client.post("/v1/maps/clouds/query", files={"file": ("q", npy_bytes(0))},
                          data={"k": 1, "prior_northing": 400.0})
    assert partial.status_code == 422 and "all three" in partial.json()["error"]


def test_ivf_map_answers_like_exact(client) -> None:
    make_map(client, "exact", "cloud", "exact")
    make_map(client, "ivf", "cloud", "ivf")
    for i in range(6):
        add(client, "exact", npy_bytes(i), float(i), 0.0)
        add(client, "ivf", npy_bytes(i), float(i), 0.0)
    answers = [[r["place"]["northing"]
                for r in client.post(f"/v1/maps/{name}/query", files={"file": ("q", npy_bytes(9))},
                                     data={"k": 6}).json()["results"]]
               for name in ("exact", "ivf")]
    assert answers[0] == answers[1]


def test_upload_of_the_wrong_modality_is_refused(client) -> None:
    make_map(client, "images", "image")
    response = add(client, "images", npy_bytes(0), 0.0, 0.0)
    assert response.status_code == 422
    assert "holds image places" in response.json()["error"] and "is NPY, a point cloud" in response.json()["error"]


def test_metrics_count_requests_and_encodes(client) -> None:
    make_map(client, "clouds", "cloud")
    add(client, "clouds", npy_bytes(0), 0.0, 0.0)
    text = client.get("/metrics").text
    assert 'vxp_http_requests_total{method="POST",route="/v1/maps/{name}/places",status="201"}' in text
    assert 'vxp_encode_duration_seconds_count{modality="cloud"}' in text
    assert "vxp_index_places" in text and "vxp_http_request_duration_seconds_bucket" in text


def test_openapi_spec_describes_every_route(client) -> None:
    spec = client.get("/openapi.json").json()
    assert {"/v1/maps", "/v1/maps/{name}/places", "/v1/maps/{name}/places/bulk", "/v1/maps/{name}/query",
            "/v1/maps/{name}/query/descriptor", "/v1/encode", "/v1/jobs/{job_id}", "/v1/health", "/v1/ready",
            "/metrics"} <= set(spec["paths"])
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    # Reads are open unless a read token is configured, so the token is optional there ({}); writes need it.
    assert spec["paths"]["/v1/maps"]["get"]["security"] == [{"HTTPBearer": []}, {}]
    assert spec["paths"]["/v1/maps"]["post"]["security"] == [{"HTTPBearer": []}]


def test_undeclared_methods_are_405_naming_every_method_of_the_path(client) -> None:
    for method, path, allow in [("OPTIONS", "/v1/maps", "GET, POST"), ("GET", "/v1/maps/m/places/bulk", "POST"),
                                ("PUT", "/v1/maps/m/places/1", "DELETE, GET")]:
        response = client.request(method, path)
        assert (response.status_code, response.headers["allow"]) == (405, allow), (method, path)
        assert response.json() == {"error": "Method Not Allowed"}


def test_ready_waits_for_the_indexes_while_health_answers(make_client, monkeypatch) -> None:
    import threading

    from service.index import MapIndex

    client = make_client()
    make_map(client, "m", "cloud")
    client.__exit__(None, None, None)
    release = threading.Event()
    original = MapIndex.load
    monkeypatch.setattr(MapIndex, "load", lambda self: (release.wait(30), original(self))[1])
    with TestClient(client.app, raise_server_exceptions=False) as restarted:
        assert restarted.get("/v1/health").status_code == 200
        assert restarted.get("/v1/ready").status_code == 503
        busy = restarted.get("/v1/maps/m")
        assert busy.status_code == 503 and "loading" in busy.json()["error"]
        release.set()
        wait_ready(restarted)
        assert restarted.get("/v1/maps/m").json()["size"] == 0


def test_an_upload_within_the_body_limit_is_parsed_in_memory(client, monkeypatch) -> None:
    """Starlette spools files past 1 MB to a temporary file; the service keeps them in memory up to its body limit
    (they are read whole anyway): a 3.2 MB cloud is encoded without a temporary file."""
    import tempfile

    def no_disk(*args, **kwargs):
        raise AssertionError("the upload was spooled to a temporary file")

    monkeypatch.setattr(tempfile, "TemporaryFile", no_disk)
    data = npy_bytes(1, n=200_000)
    assert len(data) > 3 << 20
    response = client.post("/v1/encode", files={"file": ("big.npy", data)})
    assert response.status_code == 200, response.text
    assert response.json()["dim"] == DIM
