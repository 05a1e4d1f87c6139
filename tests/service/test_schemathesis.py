"""Property-based run over the whole OpenAPI spec (schemathesis, in-process): no 5xx, no response that breaks the
schema, with and without the admin token. The number of cases per operation is bounded to keep the suite fast."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings

from service.main import create_app
from service.settings import Settings
from tests.service.conftest import ADMIN, READER, build_artifacts, npy_bytes, wait_ready

CASES_PER_OPERATION = 12


def _filled_store(tmp: Path) -> Settings:
    """Settings whose store holds a map with a few places, filled by an app that has been shut down again."""
    artifacts = build_artifacts(tmp / "artifacts")
    # With a read token every operation needs a bearer token, as the spec's security says.
    settings = Settings(artifacts=artifacts, store=tmp / "store", admin_token=ADMIN, read_token=READER, threads=1)
    headers = {"Authorization": f"Bearer {ADMIN}"}
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        client.post("/v1/maps", json={"name": "town-day", "modality": "cloud"}, headers=headers).raise_for_status()
        for i in range(3):
            client.post("/v1/maps/town-day/places", files={"file": ("c.npy", npy_bytes(i))},
                        data={"northing": i, "easting": 0}, headers=headers).raise_for_status()
    return settings


@pytest.mark.slow
def test_api_conforms_to_its_schema(tmp_path: Path) -> None:
    # Schemathesis runs the app's lifespan itself (and ends it at teardown): the app under test is started
    # by it alone, since a second lifespan on the same store is refused (the store lock).
    schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(_filled_store(tmp_path)))
    ready = schema["/v1/ready"]["GET"]
    deadline = time.monotonic() + 30
    while ready.Case().call().status_code != 200:  # the indexes load in the background
        assert time.monotonic() < deadline, "the app did not become ready"
        time.sleep(0.05)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 14
    for operation in operations:
        _run(operation)


def _run(operation) -> None:
    @given(case=operation.as_strategy())
    @settings(max_examples=CASES_PER_OPERATION, deadline=None, suppress_health_check=list(HealthCheck),
              derandomize=True, database=None)
    def check(case) -> None:
        # Random bytes as an upload are rightly refused (415/422), so "schema-valid data is accepted" cannot hold
        # for file endpoints: that one check is left out; server errors and schema conformance are all checked.
        excluded = [schemathesis.checks.positive_data_acceptance]
        case.call_and_validate(excluded_checks=excluded)
        case.call_and_validate(headers={"Authorization": f"Bearer {ADMIN}"}, excluded_checks=excluded)

    check()
