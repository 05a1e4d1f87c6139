"""The Server-Timing header (service/timing.py): every stage of a query named, with durations that add up."""

from __future__ import annotations

from service.timing import header_value, parse_header
from tests.service.conftest import DIM, admin, npy_bytes


def test_a_query_names_where_its_time_went(client) -> None:
    assert client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=admin()).status_code == 201
    added = client.post("/v1/maps/m/places", files={"file": ("a.npy", npy_bytes(1))},
                        data={"northing": 1.0, "easting": 2.0}, headers=admin())
    assert added.status_code in (200, 201), added.text
    response = client.post("/v1/maps/m/query", files={"file": ("q.npy", npy_bytes(2))}, data={"k": 1})
    assert response.status_code == 200, response.text
    timing = parse_header(response.headers["server-timing"])
    assert list(timing) == ["parse", "read", "decode", "encode", "search", "serialise", "total"]
    assert all(ms >= 0 for ms in timing.values())
    # the stages do not overlap; each of the seven figures is rounded to 0.001 ms in the header
    assert sum(v for k, v in timing.items() if k != "total") <= timing["total"] + 7 * 0.0005
    descriptor = client.post("/v1/maps/m/query/descriptor", json={"descriptor": [0.0] * DIM, "k": 1})
    assert descriptor.status_code == 200, descriptor.text
    assert list(parse_header(descriptor.headers["server-timing"])) == ["parse", "search", "serialise", "total"]
    assert "total" in parse_header(client.get("/v1/health").headers["server-timing"])  # every response has one


def test_the_header_round_trips() -> None:
    record = {"_handler_start": 1.0, "decode": 0.004, "_handler_end": 1.01}
    value = header_value(record, arrived=0.999, now=1.012)
    assert parse_header(value) == {"parse": 1.0, "decode": 4.0, "serialise": 2.0, "total": 13.0}
    assert parse_header('cache;desc="hit", db;dur=53') == {"db": 53.0}
