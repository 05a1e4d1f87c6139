"""The store's schema version: a store written by the previous release (tests/data/store_v1, committed) is migrated
at start and serves its maps; a fresh store and a migrated one have the same schema; a newer store is refused."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from service.errors import ConfigError
from service.store import SCHEMA_VERSION, Store, schema_version
from tests.service.conftest import ADMIN, png_bytes, wait_ready

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "store_v1"
ALL_PLACES = "SELECT id, map_id, content_hash, northing, tags, descriptor FROM places ORDER BY id"


def _schema(path: Path) -> list[tuple[str, str]]:
    with sqlite3.connect(path) as conn:
        rows = conn.execute("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL ORDER BY name").fetchall()
    return [(name, " ".join(sql.split())) for name, sql in rows]


def _old_store(tmp_path: Path) -> Path:
    folder = tmp_path / "store"
    shutil.copytree(FIXTURE / "store", folder)
    return folder


def test_the_fixture_is_a_version_1_store() -> None:
    with sqlite3.connect(FIXTURE / "store" / "vxp.sqlite3") as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 0
        assert schema_version(conn) == 1
        columns = [row[1] for row in conn.execute("PRAGMA table_info(maps)")]
    assert "profile" not in columns


def test_an_old_store_is_migrated_keeping_every_place_and_a_backup(tmp_path: Path) -> None:
    folder = _old_store(tmp_path)
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        before = conn.execute(ALL_PLACES).fetchall()
    store = Store(folder)
    try:
        maps = {m.name: m for m in store.list_maps()}
        assert {name: (m.modality, m.index_kind, m.size) for name, m in maps.items()} == {
            "town-day": ("cloud", "exact", 3), "town-images": ("image", "hnsw", 4)}
        assert all(m.point_layout == "auto" and m.profile == {} for m in maps.values())
        ids, vectors = store.descriptors(maps["town-day"].id, 16)
        assert ids.tolist() == [1, 2, 3] and np.isfinite(vectors).all()
        assert store.get_place(maps["town-day"].id, 2).tags == {"run": "day"}
    finally:
        store.close()
    with sqlite3.connect(folder / "vxp.sqlite3") as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        after = conn.execute(ALL_PLACES).fetchall()
        assert conn.execute("SELECT kind, status FROM jobs").fetchall() == [("places", "done")]
    assert after == before
    backup = folder / "vxp.sqlite3.v1.bak"
    assert _schema(backup) == _schema(FIXTURE / "store" / "vxp.sqlite3")


def test_a_fresh_store_and_a_migrated_one_have_the_same_schema(tmp_path: Path) -> None:
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    Store(fresh).close()
    migrated = _old_store(tmp_path)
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


def test_the_service_serves_the_maps_of_an_old_store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    folder = _old_store(tmp_path)
    monkeypatch.setenv("VXP_ARTIFACTS", str(FIXTURE / "artifacts"))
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
