"""The service and `vxp eval ARTIFACTS` agree on the export of the tiny trained run: the town's samples sent through
/v1/encode give the descriptors the evaluation computes for them (model/eval/artifacts.py), and a map filled with
one run answers the other run's test-region queries with the evaluation's top-k wherever the distances leave no
near tie to order."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from model.data.format import PlaceDataset, read_dataset
from model.eval.artifacts import artifact_descriptors
from model.eval.recall import RunSamples, rank_database
from tests.service.conftest import ADMIN, admin, wait_ready

K = 3
EVERY = 3  # every third sample of each run through /v1/encode (11 of the tiny town's 32 per run and modality)
MIN_GAP = 1e-3  # relative gap between successive distances of the evaluation's ranking for its order to be clear


@pytest.fixture
def client(artifacts: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator:
    """The service over the exported artifacts and a fresh store."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    for key, value in {"ARTIFACTS": artifacts, "STORE": tmp_path / "store", "ADMIN_TOKEN": ADMIN, "THREADS": 1}.items():
        monkeypatch.setenv(f"VXP_{key}", str(value))
    with TestClient(create_app(Settings.from_env()), raise_server_exceptions=False) as test_client:
        wait_ready(test_client)
        yield test_client


def upload(dataset: PlaceDataset, index: int, modality: str) -> dict[str, object]:
    """The sample's file as stored in the dataset, as a multipart upload (clouds: KITTI .bin, x y z intensity)."""
    sample = dataset.samples[index]
    path = Path(sample.image if modality == "image" else sample.cloud)
    return {"files": {"file": (path.name, path.read_bytes())}, "data": {} if modality == "image" else
            {"point_layout": "xyzi"}}


def cosine(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return (x * y).sum(-1) / np.linalg.norm(x, axis=-1) / np.linalg.norm(y, axis=-1)


def test_encode_gives_the_descriptors_of_vxp_eval(client, artifacts: Path, town: Path) -> None:
    dataset = read_dataset(town)
    for modality in ("image", "cloud"):
        evaluated = artifact_descriptors(artifacts, dataset, modality, progress=False)
        for run in dataset.runs:
            served = []
            for index in dataset.run_indices(run)[::EVERY]:
                response = client.post("/v1/encode", **upload(dataset, int(index), modality))
                assert response.status_code == 200, response.text
                assert response.json()["modality"] == modality
                served.append(response.json()["descriptor"])
            assert cosine(np.array(served), evaluated[run][::EVERY]).min() >= 0.9999, (modality, run)


def test_a_map_of_one_run_gives_the_evaluation_s_top_k(client, artifacts: Path, town: Path) -> None:
    """2D-2D: the tiny run's cloud descriptors are all but identical (its cloud network is barely trained), so a cloud
    map's rankings are near ties throughout; the image rankings have clear gaps."""
    database_modality = "image"
    dataset = read_dataset(town)
    query_run, database_run = dataset.runs[0], dataset.runs[1]
    name = f"{database_run}-{database_modality}"
    created = client.post("/v1/maps", json={"name": name, "modality": database_modality, "index_kind": "exact"},
                          headers=admin())
    assert created.status_code == 201, created.text
    database = dataset.run_indices(database_run)
    for row, index in enumerate(database):
        sample = dataset.samples[int(index)]
        form = upload(dataset, int(index), database_modality)
        form["data"] |= {"northing": sample.northing, "easting": sample.easting, "tags": json.dumps({"row": str(row)})}
        assert client.post(f"/v1/maps/{name}/places", headers=admin(), **form).status_code == 201

    queries = np.flatnonzero(RunSamples.from_dataset(dataset, query_run).is_query)  # the evaluation's queries
    query_table = artifact_descriptors(artifacts, dataset, "image", progress=False)[query_run][queries]
    database_table = artifact_descriptors(artifacts, dataset, database_modality, progress=False)[database_run]
    ranking = rank_database(query_table, database_table, K + 1)
    compared = 0
    for query, (row, ranked) in enumerate(zip(queries, ranking)):
        distances = np.linalg.norm(database_table[ranked] - query_table[query], axis=1)
        if np.min(np.diff(distances)) < MIN_GAP * distances[-1]:
            continue  # a near tie within the top k (or at its edge): either order is right
        form = upload(dataset, int(dataset.run_indices(query_run)[row]), "image")
        form["data"] |= {"k": str(K)}
        response = client.post(f"/v1/maps/{name}/query", **form)
        assert response.status_code == 200, response.text
        hits = response.json()["results"]
        assert [int(hit["place"]["tags"]["row"]) for hit in hits] == ranked[:K].tolist(), (query, hits)
        np.testing.assert_allclose([hit["distance"] for hit in hits], distances[:K], rtol=1e-3, atol=1e-4)
        compared += 1
    assert compared > 0, f"no query of {len(queries)} has clear gaps in its top {K}"
