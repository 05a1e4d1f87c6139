"""Clients are generated from the OpenAPI spec: the committed docs/openapi.json is the app's, and a Python client
generated from it by openapi-python-client (warnings fail the generation) drives the service end to end."""

from __future__ import annotations

import importlib
import io
import json
import subprocess
import sys
from pathlib import Path

from service.cli import openapi_spec

from .conftest import ADMIN, npy_bytes, wait_ready

SPEC = Path(__file__).resolve().parents[2] / "docs" / "openapi.json"


def test_the_committed_spec_is_the_apps() -> None:
    assert json.loads(SPEC.read_text()) == openapi_spec(), (
        "docs/openapi.json is stale: run `vxp serve --openapi docs/openapi.json`"
    )


def generated_client(tmp_path: Path):
    config = tmp_path / "client.yaml"
    config.write_text("package_name_override: vxp_client\nproject_name_override: vxp-client\npost_hooks: []\n")
    out = tmp_path / "generated"
    generator = Path(sys.executable).with_name("openapi-python-client")
    result = subprocess.run(
        [str(generator), "generate", "--path", str(SPEC), "--meta", "none", "--output-path", str(out / "vxp_client"),
         "--config", str(config), "--fail-on-warning"],
        check=False, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    sys.path.insert(0, str(out))
    try:
        return importlib.import_module("vxp_client")
    finally:
        sys.path.remove(str(out))


def test_a_generated_client_creates_fills_and_queries_a_map(tmp_path: Path, make_client) -> None:
    vxp_client = generated_client(tmp_path)
    from vxp_client.api.maps import create_map, show_map
    from vxp_client.api.places import add_place
    from vxp_client.api.query import query_file
    from vxp_client.models import BodyAddPlace, BodyQueryFile, ErrorBody, MapCreate, MapCreateModality, MapOut, QueryOut
    from vxp_client.types import File

    http = make_client(VXP_ADMIN_TOKEN=ADMIN)
    wait_ready(http)
    http.headers["Authorization"] = f"Bearer {ADMIN}"
    client = vxp_client.Client(base_url="http://testserver")
    client.set_httpx_client(http)  # FastAPI's TestClient is an httpx.Client: the generated code runs unchanged

    made = create_map.sync(client=client, body=MapCreate(name="street", modality=MapCreateModality.CLOUD))
    assert isinstance(made, MapOut) and made.name == "street"
    for i in range(3):
        body = BodyAddPlace(file=File(payload=io.BytesIO(npy_bytes(i)), file_name=f"c{i}.npy"), northing=10.0 * i,
                            easting=5.0)
        placed = add_place.sync_detailed(name="street", client=client, body=body)
        assert placed.status_code in (200, 201), placed.content
    assert show_map.sync(name="street", client=client).size == 3

    answer = query_file.sync(name="street", client=client,
                             body=BodyQueryFile(file=File(payload=io.BytesIO(npy_bytes(1)), file_name="q.npy"), k=2))
    assert isinstance(answer, QueryOut) and len(answer.results) == 2
    assert answer.results[0].place.northing == 10.0 and answer.results[0].distance < 1e-4  # the same scan

    missing = query_file.sync_detailed(name="nowhere", client=client,
                                       body=BodyQueryFile(file=File(payload=io.BytesIO(npy_bytes(1)),
                                                                    file_name="q.npy")))
    assert missing.status_code == 404 and isinstance(missing.parsed, ErrorBody) and "nowhere" in missing.parsed.error
