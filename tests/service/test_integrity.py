"""Corruption of what the service persists is found, named and repaired or refused, never served: index files
checked against their sidecars, descriptor rows against their checksums, and `vxp store check` on a stopped store."""

from __future__ import annotations

import logging
import sqlite3
import struct
from pathlib import Path

import numpy as np
import pytest

from service.index import MapIndex, sidecar_path
from service.store import Pose, Store, descriptor_checksum
from tests.service.conftest import admin, npy_bytes
from tests.service.test_api import add, make_map
from vxp.cli import main as vxp

PLACES = 80  # 80 x 16 float32: 5 KiB of vectors, of which the damage zeroes 4 KiB
RNG = np.random.default_rng(7)


def filled(make_client):
    """A service with an exact cloud map 'm' of PLACES places at northing 10 i; (client, place ids)."""
    client = make_client()
    make_map(client, "m", "cloud")
    ids = []
    for i in range(PLACES):
        response = add(client, "m", npy_bytes(i), 10.0 * i, 0.0)
        assert response.status_code == 201, response.text
        ids.append(response.json()["id"])
    return client, ids


def stop(client) -> Path:
    """Stop the service (it saves its index); the store folder."""
    folder = client.app.state.settings.store
    client.__exit__(None, None, None)
    return folder


def record_descriptors(folder: Path) -> dict[int, bytes]:
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        return dict(conn.execute("SELECT id, descriptor FROM places"))


def reference_queries(descriptors: dict[int, bytes]) -> list[list[float]]:
    """Each place's own descriptor, and as many random ones."""
    own = [np.frombuffer(blob, "<f4") for blob in descriptors.values()]
    scale = np.abs(np.stack(own)).mean()
    return [v.tolist() for v in own] + [(RNG.normal(size=own[0].size) * scale).tolist() for _ in own]


def answers(client, queries: list[list[float]], **body) -> list[list[tuple[int, float]]]:
    out = []
    for descriptor in queries:
        response = client.post("/v1/maps/m/query/descriptor", json={"descriptor": descriptor, "k": 5, **body})
        assert response.status_code == 200, response.text
        out.append([(hit["place"]["id"], round(hit["distance"], 4)) for hit in response.json()["results"]])
    return out


def write_blob(folder: Path, place_id: int, blob: bytes, checksum: int | None = None) -> None:
    """Replace a place's descriptor in SQLite (and its checksum, when given), as damage or a forger would."""
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        conn.execute("UPDATE places SET descriptor = ? WHERE id = ?", (blob, place_id))
        if checksum is not None:
            conn.execute("UPDATE places SET descriptor_checksum = ? WHERE id = ?", (checksum, place_id))


def flipped(blob: bytes, at: int = 5) -> bytes:
    return blob[:at] + bytes([blob[at] ^ 0x10]) + blob[at + 1:]


def zero_vectors(folder: Path, first: bytes) -> Path:
    """Zero 4 KiB of the vectors in the map's index file, from its first place's (the file keeps its size)."""
    path = folder / "indexes" / "map_1.faiss"
    data = bytearray(path.read_bytes())
    start = data.index(first)
    assert start + 4096 <= len(data)
    data[start:start + 4096] = bytes(4096)
    size = path.stat().st_size
    path.write_bytes(bytes(data))
    assert path.stat().st_size == size
    return path


def store_check(folder: Path, capsys) -> tuple[int, str]:
    code = vxp(["store", "check", str(folder)])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_zeroed_index_vectors_are_rebuilt_from_the_record(make_client, caplog, capsys) -> None:
    client, ids = filled(make_client)
    folder = stop(client)
    descriptors = record_descriptors(folder)
    queries = reference_queries(descriptors)
    loaded = make_client()
    before = answers(loaded, queries)  # the saved index, loaded
    assert [a[0] for a in before[:PLACES]] == [(i, 0.0) for i in ids]
    folder = stop(loaded)
    path = zero_vectors(folder, descriptors[ids[0]])
    code, out = store_check(folder, capsys)
    assert code == 1 and str(path) in out and "does not match its checksum" in out, out
    caplog.set_level(logging.WARNING, logger="vxp.service")
    again = make_client()
    assert answers(again, queries) == before  # 0 silent wrong answers
    assert any(str(path) in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    shown = again.get("/v1/maps/m").json()
    assert shown["index_size"] == PLACES and shown["integrity"]["damaged_places"] == []
    assert "map_1.faiss" in shown["integrity"]["repairs"][0] and "rebuilt" in shown["integrity"]["repairs"][0]
    folder = stop(again)
    assert store_check(folder, capsys)[0] == 0  # the rebuilt index was saved with its sidecar


def test_a_flipped_descriptor_is_restored_from_the_index_files_copy(make_client, caplog) -> None:
    client, ids = filled(make_client)
    folder = stop(client)
    descriptors = record_descriptors(folder)
    queries = reference_queries(descriptors)
    write_blob(folder, ids[7], flipped(descriptors[ids[7]]))
    caplog.set_level(logging.WARNING, logger="vxp.service")
    again = make_client()
    assert answers(again, queries[:PLACES])[7][0] == (ids[7], 0.0)
    shown = again.get("/v1/maps/m").json()["integrity"]
    assert shown["damaged_places"] == []
    assert f"place {ids[7]}: descriptor restored from map_1.faiss" in shown["repairs"][0]
    assert any(f"place {ids[7]} restored" in r.getMessage() for r in caplog.records)
    assert record_descriptors(stop(again))[ids[7]] == descriptors[ids[7]]


def test_a_flipped_descriptor_is_named_left_out_and_repaired_by_a_new_upload(make_client, caplog, capsys) -> None:
    client, ids = filled(make_client)
    folder = stop(client)
    descriptors = record_descriptors(folder)
    damaged, deleted = ids[7], ids[9]
    for place_id in (damaged, deleted):
        write_blob(folder, place_id, flipped(descriptors[place_id]))
    index_file = folder / "indexes" / "map_1.faiss"
    index_file.unlink()  # no copy to restore them from
    sidecar_path(index_file).unlink()
    code, out = store_check(folder, capsys)
    assert code == 1 and f"place {damaged}: the descriptor fails its checksum" in out and f"place {deleted}:" in out
    caplog.set_level(logging.WARNING, logger="vxp.service")
    again = make_client()
    warning = next(r.getMessage() for r in caplog.records if "damaged places" in r.getMessage())
    assert "map m" in warning and f"place {damaged}" in warning and f"place {deleted}" in warning
    shown = again.get("/v1/maps/m").json()
    assert shown["integrity"]["damaged_places"] == [damaged, deleted]
    assert (shown["size"], shown["index_size"]) == (PLACES, PLACES - 2)
    own = np.frombuffer(descriptors[damaged], "<f4").tolist()
    for body in ({}, {"prior": {"northing": 70.0, "easting": 0.0, "radius": 25.0}}):
        answer = again.post("/v1/maps/m/query/descriptor", json={"descriptor": own, "k": 5, **body}).json()
        assert damaged not in [hit["place"]["id"] for hit in answer["results"]]  # never served from a damaged row
        assert answer["damaged_places"] == [damaged, deleted]  # and the answer says what it lacks
    # The admin's repair: the same file at the same pose again, or a delete.
    response = add(again, "m", npy_bytes(7), 70.0, 0.0)
    assert response.status_code == 200 and response.json()["id"] == damaged, response.text
    assert again.delete(f"/v1/maps/m/places/{deleted}", headers=admin()).status_code == 204
    answer = again.post("/v1/maps/m/query/descriptor", json={"descriptor": own, "k": 1}).json()
    assert answer["results"][0]["place"]["id"] == damaged and answer["results"][0]["distance"] < 1e-5
    assert answer["damaged_places"] == [] and again.get("/v1/maps/m").json()["integrity"]["damaged_places"] == []
    assert store_check(stop(again), capsys)[0] == 0


def test_a_row_damaged_while_serving_is_named_by_prior_searches(make_client) -> None:
    client, ids = filled(make_client)
    folder = client.app.state.settings.store
    blob = record_descriptors(folder)[ids[3]]
    write_blob(folder, ids[3], flipped(blob, at=0))
    answer = client.post("/v1/maps/m/query/descriptor", json={
        "descriptor": np.frombuffer(blob, "<f4").tolist(), "k": 3,
        "prior": {"northing": 30.0, "easting": 0.0, "radius": 15.0}}).json()
    assert ids[3] not in [hit["place"]["id"] for hit in answer["results"]] and answer["damaged_places"] == [ids[3]]
    assert client.get("/v1/maps/m").json()["integrity"]["damaged_places"] == [ids[3]]


def test_a_nan_descriptor_with_a_matching_checksum_is_named(make_client, caplog, capsys) -> None:
    client, ids = filled(make_client)
    folder = stop(client)
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        content_hash = conn.execute("SELECT content_hash FROM places WHERE id = ?", (ids[2],)).fetchone()[0]
    blob = struct.pack("<16f", *([float("nan")] + [0.0] * 15))
    write_blob(folder, ids[2], blob, descriptor_checksum(content_hash, blob))
    code, out = store_check(folder, capsys)
    assert code == 1 and f"place {ids[2]}: the descriptor holds NaN or infinite values" in out, out
    caplog.set_level(logging.WARNING, logger="vxp.service")
    again = make_client()
    assert again.get("/v1/maps/m").json()["integrity"]["damaged_places"] == [ids[2]]
    assert any("NaN" in r.getMessage() and f"place {ids[2]}" in r.getMessage() for r in caplog.records)


def test_store_check_is_clean_on_a_clean_store_and_refuses_one_in_use(make_client, capsys, tmp_path) -> None:
    client, _ = filled(make_client)
    folder = client.app.state.settings.store
    code, out = store_check(folder, capsys)
    assert code == 2 and "in use" in out and len(out.strip().splitlines()) == 1, out
    stop(client)
    code, out = store_check(folder, capsys)
    assert code == 0 and f"map m (id 1, exact): {PLACES} places, 0 damaged; map_1.faiss ok" in out, out
    assert "no damage found" in out
    code, out = store_check(tmp_path / "nothing", capsys)
    assert code == 2 and "is not a store" in out and not (tmp_path / "nothing").exists()


@pytest.fixture
def saved(tmp_path) -> tuple[Store, MapIndex]:
    """A store with 20 places and a saved index of them."""
    store = Store(tmp_path / "store")
    record = store.create_map("m", "cloud", "hnsw", "h" * 64, 8)
    for i, vector in enumerate(np.random.default_rng(0).normal(size=(20, 8)).astype(np.float32)):
        store.add_place(record.id, f"hash{i}", Pose(float(i), 0.0), {}, vector)
    (tmp_path / "indexes").mkdir()
    index = MapIndex(record, store, tmp_path / "indexes")
    index.load()
    assert index.save_if_changed()
    yield store, index
    store.close()


def test_an_index_file_without_sidecar_or_torn_from_it_is_rebuilt_once(saved) -> None:
    store, index = saved
    sidecar = sidecar_path(index.path)
    sidecar.unlink()  # a file of a store written before sidecars
    again = MapIndex(store.get_map("m"), store, index.path.parent)
    assert again.load() == "rebuilt" and "no checksum" in again.repairs[0]
    assert again.save_if_changed(force=True) and sidecar.is_file()
    assert MapIndex(store.get_map("m"), store, index.path.parent).load() == "loaded"
    old = sidecar.read_bytes()
    store.add_place(store.get_map("m").id, "late", Pose(99.0, 0.0), {}, np.ones(8, np.float32))
    again = MapIndex(store.get_map("m"), store, index.path.parent)
    again.load()
    assert again.save_if_changed(force=True)
    sidecar.write_bytes(old)  # a kill between the index file's write and its sidecar's
    torn = MapIndex(store.get_map("m"), store, index.path.parent)
    assert torn.load() == "rebuilt" and torn.size == 21 and "does not match its checksum" in torn.repairs[0]


def test_an_hnsw_index_file_restores_a_damaged_row(saved) -> None:
    store, index = saved
    conn = store._conn()
    rows = dict(conn.execute("SELECT id, descriptor FROM places"))
    conn.execute("UPDATE places SET descriptor = ? WHERE id = 4", (flipped(rows[4]),))
    again = MapIndex(store.get_map("m"), store, index.path.parent)
    assert again.load() == "loaded" and again.damaged == {}
    assert dict(conn.execute("SELECT id, descriptor FROM places"))[4] == rows[4]
    assert len(again.repairs) == 1 and "place 4: descriptor restored" in again.repairs[0]
