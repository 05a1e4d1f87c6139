"""The store's schema version: stores written by earlier releases (tests/data/store_v1 and store_v2, committed) are
migrated at start and serve their maps; a fresh store and a migrated one have the same schema; a newer store is
refused."""

from __future__ import annotations

import shutil
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from service.errors import ConfigError
from service.store import SCHEMA_VERSION, Store, descriptor_checksum, schema_version
from tests.service.conftest import ADMIN, png_bytes, wait_ready

DATA = Path(__file__).resolve().parents[1] / "data"
ARTIFACTS = DATA / "store_v1" / "artifacts"  # the store_v2 fixture was written with the same encoders
OLD_STORES = {1: DATA / "store_v1" / "store", 2: DATA / "store_v2" / "store"}
TOWN_DAY_PROFILES = {1: {}, 2: {"lidar_to_encoder": [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                                                     [0.0, 0.0, 0.0, 1.0]]}}
ALL_PLACES = "SELECT id, map_id, content_hash, northing, tags, descriptor FROM places ORDER BY id"


def _read_only(path: Path) -> sqlite3.Connection:
    """A connection that writes nothing beside the file: no -wal or -shm appears next to a committed fixture while a
    test running beside this one copies its folder."""
    return sqlite3.connect(f"file:{path}?immutable=1", uri=True)


def _schema(path: Path) -> list[tuple[str, str]]:
    with closing(_read_only(path)) as conn:
        rows = conn.execute("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL ORDER BY name").fetchall()
    return [(name, " ".join(sql.split())) for name, sql in rows]


def _old_store(tmp_path: Path, version: int = 1) -> Path:
    folder = tmp_path / f"store_v{version}"
    shutil.copytree(OLD_STORES[version], folder, ignore=shutil.ignore_patterns("*-wal", "*-shm"))
    return folder


def test_the_fixture_is_a_version_1_store() -> None:
    with closing(_read_only(OLD_STORES[1] / "vxp.sqlite3")) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 0
        assert schema_version(conn) == 1
        columns = [row[1] for row in conn.execute("PRAGMA table_info(maps)")]
    assert "profile" not in columns


def test_the_second_fixture_is_a_version_2_store() -> None:
    with closing(_read_only(OLD_STORES[2] / "vxp.sqlite3")) as conn:
        assert schema_version(conn) == 2
        columns = [row[1] for row in conn.execute("PRAGMA table_info(places)")]
    assert "descriptor_checksum" not in columns


@pytest.mark.parametrize("version", sorted(OLD_STORES))
def test_an_old_store_is_migrated_keeping_every_place_and_a_backup(tmp_path: Path, version: int) -> None:
    folder = _old_store(tmp_path, version)
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        before = conn.execute(ALL_PLACES).fetchall()
    store = Store(folder)
    try:
        maps = {m.name: m for m in store.list_maps()}
        assert {name: (m.modality, m.index_kind, m.size) for name, m in maps.items()} == {
            "town-day": ("cloud", "exact", 3), "town-images": ("image", "hnsw", 4)}
        assert all(m.point_layout == "auto" for m in maps.values())
        assert maps["town-day"].profile == TOWN_DAY_PROFILES[version] and maps["town-images"].profile == {}
        ids, vectors, damaged = store.descriptors(maps["town-day"].id, 16)
        assert ids.tolist() == [1, 2, 3] and np.isfinite(vectors).all() and damaged == {}
        assert store.get_place(maps["town-day"].id, 2).tags == {"run": "day"}
    finally:
        store.close()
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        after = conn.execute(ALL_PLACES).fetchall()
        assert conn.execute("SELECT kind, status FROM jobs").fetchall() == [("places", "done")]
        assert conn.execute("SELECT map_name FROM jobs").fetchall() == [("town-images",)]
        assert conn.execute("SELECT COUNT(*) FROM places WHERE descriptor_checksum = 0").fetchone()[0] == 0
    assert after == before
    backup = folder / f"vxp.sqlite3.v{version}.bak"
    assert _schema(backup) == _schema(OLD_STORES[version] / "vxp.sqlite3")


@pytest.mark.parametrize("version", sorted(OLD_STORES))
def test_a_migrated_store_has_each_descriptors_checksum_and_keeps_jobs_of_a_deleted_map(
        tmp_path: Path, version: int) -> None:
    folder = _old_store(tmp_path, version)
    store = Store(folder)
    try:
        images = store.get_map("town-images")
        (job,) = store.list_jobs("town-images", (), 0, 10)[0]
        store.delete_map(images.id)
        job = store.get_job(job.id)  # version 2 deleted a map's jobs with it
        assert (job.map_name, job.status, job.added) == ("town-images", "done", 4)
    finally:
        store.close()
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        rows = conn.execute("SELECT content_hash, descriptor, descriptor_checksum FROM places").fetchall()
    assert len(rows) == 3 and all(descriptor_checksum(h, blob) == checksum for h, blob, checksum in rows)


@pytest.mark.parametrize("version", sorted(OLD_STORES))
def test_a_fresh_store_and_a_migrated_one_have_the_same_schema(tmp_path: Path, version: int) -> None:
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    Store(fresh).close()
    migrated = _old_store(tmp_path, version)
    Store(migrated).close()
    assert _schema(fresh / "vxp.sqlite3") == _schema(migrated / "vxp.sqlite3")
    with sqlite3.connect(fresh / "vxp.sqlite3") as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION


def test_a_store_of_a_newer_release_is_refused(tmp_path: Path) -> None:
    folder = _old_store(tmp_path)
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(ConfigError, match=f"schema version {SCHEMA_VERSION + 1}.*upgrade VXP"):
        Store(folder)


@pytest.mark.parametrize("version", sorted(OLD_STORES))
def test_the_service_serves_the_maps_of_an_old_store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     version: int) -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    folder = _old_store(tmp_path, version)
    monkeypatch.setenv("VXP_ARTIFACTS", str(ARTIFACTS))
    monkeypatch.setenv("VXP_STORE", str(folder))
    monkeypatch.setenv("VXP_ADMIN_TOKEN", ADMIN)
    monkeypatch.setenv("VXP_THREADS", "1")
    with TestClient(create_app(Settings.from_env()), raise_server_exceptions=False) as client:
        wait_ready(client)
        maps = {m["name"]: m for m in client.get("/v1/maps").json()["maps"]}
        assert {name: (m["size"], m["index_size"], m["comparable"]) for name, m in maps.items()} == {
            "town-day": (3, 3, True), "town-images": (4, 4, True)}
        assert maps["town-day"]["point_layout"] == "auto"
        place = client.get("/v1/maps/town-images/places").json()["places"][2]  # im2.png, from png_bytes(2)
        answer = client.post("/v1/maps/town-images/query", files={"file": ("q.png", png_bytes(2))}, data={"k": "2"})
        assert answer.status_code == 200, answer.text
        top = answer.json()["results"][0]
        assert top["place"]["id"] == place["id"] and top["distance"] == pytest.approx(0.0, abs=1e-4)
        cloud = client.get("/v1/maps/town-day/places").json()["places"]
        assert [p["tags"] for p in cloud] == [{"run": "day"}] * 3
