"""Property-based run over the whole OpenAPI spec (schemathesis, in-process): no 5xx, no response that breaks the
schema, with and without the admin token. The number of cases per operation is bounded to keep the suite fast."""

from __future__ import annotations

from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings

from service.main import create_app
from service.settings import Settings
from tests.service.conftest import ADMIN, READER, build_artifacts, npy_bytes, wait_ready

CASES_PER_OPERATION = 12


def _started_app(tmp: Path):
    """The app with its lifespan run (encoders, record, indexes) and a map holding a few places."""
    artifacts = build_artifacts(tmp / "artifacts")
    # With a read token every operation needs a bearer token, as the spec's security says.
    app = create_app(Settings(artifacts=artifacts, store=tmp / "store", admin_token=ADMIN, read_token=READER,
                              threads=1))
    client = TestClient(app)
    client.__enter__()
    wait_ready(client)
    headers = {"Authorization": f"Bearer {ADMIN}"}
    client.post("/v1/maps", json={"name": "town-day", "modality": "cloud"}, headers=headers).raise_for_status()
    for i in range(3):
        client.post("/v1/maps/town-day/places", files={"file": ("c.npy", npy_bytes(i))},
                    data={"northing": i, "easting": 0}, headers=headers).raise_for_status()
    return app, client


@pytest.mark.slow
def test_api_conforms_to_its_schema(tmp_path: Path) -> None:
    app, client = _started_app(tmp_path)
    try:
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 14
        for operation in operations:
            _run(operation)
    finally:
        client.__exit__(None, None, None)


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
