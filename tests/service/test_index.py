"""FAISS indexes derived from the record: saved atomically, checked at start, rebuilt when they disagree."""

from __future__ import annotations

import os
import threading

import faiss
import numpy as np
import pytest

from common.fsio import remove_temporaries, write_atomic
from service.errors import ConfigError
from service.index import HNSW_EF_SEARCH, IVF_MIN_PLACES, MapIndex, build_index, index_ids
from service.store import Pose, Store


def filled_store(tmp_path, n: int = 20, kind: str = "exact") -> tuple[Store, int, np.ndarray]:
    store = Store(tmp_path / "store")
    record = store.create_map("m", "cloud", kind, "h" * 64, 8)
    vectors = np.random.default_rng(0).normal(size=(n, 8)).astype(np.float32)
    for i, vector in enumerate(vectors):
        store.add_place(record.id, f"hash{i}", Pose(float(i), 0.0), {}, vector)
    return store, record.id, vectors


def map_index(store: Store, tmp_path) -> MapIndex:
    (tmp_path / "indexes").mkdir(exist_ok=True)
    return MapIndex(store.get_map("m"), store, tmp_path / "indexes")


def test_index_is_built_saved_and_loaded(tmp_path) -> None:
    store, _, vectors = filled_store(tmp_path)
    index = map_index(store, tmp_path)
    assert index.load() == "rebuilt" and index.size == 20  # no file yet
    assert index.save_if_changed() and not index.save_if_changed(force=True)  # saved once, then nothing changed
    assert not list((tmp_path / "indexes").glob("*.tmp"))  # the temporary file was renamed over the target
    again = map_index(store, tmp_path)
    assert again.load() == "loaded"
    distances, ids = again.search(vectors[7], 1)
    assert ids[0] == 8 and distances[0] < 1e-5  # place ids start at 1


def test_stale_index_is_rebuilt_from_the_record(tmp_path) -> None:
    store, map_id, _ = filled_store(tmp_path)
    index = map_index(store, tmp_path)
    index.load()
    index.save_if_changed()
    store.add_place(map_id, "late", Pose(99.0, 0.0), {}, np.ones(8, np.float32))  # recorded, never indexed
    reloaded = map_index(store, tmp_path)
    assert reloaded.load() == "rebuilt" and reloaded.size == 21


def test_corrupt_index_file_is_rebuilt(tmp_path) -> None:
    store, _, _ = filled_store(tmp_path)
    index = map_index(store, tmp_path)
    index.load()
    index.save_if_changed()
    index.path.write_bytes(index.path.read_bytes()[:100])
    assert map_index(store, tmp_path).load() == "rebuilt"


def test_adds_during_a_rebuild_are_neither_lost_nor_doubled(tmp_path) -> None:
    store, map_id, _ = filled_store(tmp_path, n=200)
    index = map_index(store, tmp_path)
    index.load()
    extra = np.random.default_rng(1).normal(size=(50, 8)).astype(np.float32)

    def add_many() -> None:
        for i, vector in enumerate(extra):
            place, _ = store.add_place(map_id, f"extra{i}", Pose(0.0, 0.0), {}, vector)
            index.add(place.id, vector)

    writer = threading.Thread(target=add_many)
    writer.start()
    for _ in range(5):
        index.rebuild()
        index.search(extra[0], 5)  # searches keep working on the old index while a new one is built
    writer.join()
    assert sorted(index_ids(index._index).tolist()) == store.place_ids(map_id).tolist()


def test_hnsw_and_ivf_find_the_exact_neighbours_of_stored_points(tmp_path) -> None:
    rng = np.random.default_rng(2)
    vectors = rng.normal(size=(IVF_MIN_PLACES, 16)).astype(np.float32)
    ids = np.arange(1, len(vectors) + 1, dtype=np.int64)
    for kind, inner in (("hnsw", faiss.IndexHNSWFlat), ("ivf", faiss.IndexIVFFlat)):
        index = build_index(kind, 16, ids, vectors)
        assert isinstance(faiss.downcast_index(index.index), inner)
        _, found = index.search(vectors[:50], 1)
        assert (found[:, 0] == ids[:50]).mean() >= 0.98


def test_a_saved_index_takes_the_current_search_breadth(tmp_path) -> None:
    """efSearch is stored in the index file; loading re-applies the service's value, so a change of the
    constant reaches indexes saved before it."""
    store, _, _ = filled_store(tmp_path, n=50, kind="hnsw")
    index = map_index(store, tmp_path)
    index.load()
    faiss.downcast_index(index._index.index).hnsw.efSearch = 7  # as if saved by an older version
    assert index.save_if_changed(force=True)
    saved = faiss.deserialize_index(np.fromfile(index.path, dtype=np.uint8))
    assert faiss.downcast_index(saved.index).hnsw.efSearch == 7
    again = map_index(store, tmp_path)
    assert again.load() == "loaded"
    assert faiss.downcast_index(again._index.index).hnsw.efSearch == HNSW_EF_SEARCH


def test_deleting_from_hnsw_rebuilds(tmp_path) -> None:
    store, map_id, vectors = filled_store(tmp_path, kind="hnsw")
    index = map_index(store, tmp_path)
    index.load()
    store.delete_place(map_id, 3)
    index.remove(3)
    assert index.size == 19 and 3 not in index.search(vectors[2], 19)[1]


def test_a_second_store_on_one_folder_is_refused_until_the_first_closes(tmp_path) -> None:
    first = Store(tmp_path / "store")
    with pytest.raises(ConfigError, match=rf"in use by another VXP service \(pid {os.getpid()}\)"):
        Store(tmp_path / "store")
    first.close()
    Store(tmp_path / "store").close()


def test_concurrent_writers_of_one_file_leave_it_whole(tmp_path) -> None:
    path = tmp_path / "map_1.faiss"
    contents = [bytes([i]) * 200_000 for i in range(4)]
    errors: list[BaseException] = []

    def writer(data: bytes) -> None:
        try:
            for _ in range(25):
                write_atomic(path, data)
        except BaseException as err:  # noqa: BLE001 - collected and asserted below
            errors.append(err)

    threads = [threading.Thread(target=writer, args=(data,)) for data in contents]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert path.read_bytes() in contents
    assert [p.name for p in tmp_path.iterdir()] == ["map_1.faiss"], "a temporary file was left behind"


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path) -> None:
    path = tmp_path / "map_1.faiss"
    write_atomic(path, b"old")
    with pytest.raises(TypeError):
        write_atomic(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["map_1.faiss"]


def test_temporaries_of_a_killed_writer_are_removed_at_start(tmp_path) -> None:
    (tmp_path / "map_1.faiss.k3j2.tmp").write_bytes(b"partial")
    (tmp_path / "map_1.faiss").write_bytes(b"whole")
    remove_temporaries(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["map_1.faiss"]
