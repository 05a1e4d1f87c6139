"""FAISS indexes of the maps, derived from the SQLite record (service/store.py).

One index per map, over the places' descriptors with the place ids as FAISS ids (IndexIDMap2): exact L2 by
default, HNSW or IVF for large maps. The file `indexes/map_<id>.faiss` is only a cache: it is written atomically
a moment after changes, then its sidecar `map_<id>.faiss.json` (SHA-256, size, ids, kind; `check_index_file`), and
at start an index whose file fails its sidecar (damaged, torn from it by a kill between the two writes, or written
before sidecars existed) or whose ids differ from the record's intact places is rebuilt from the record. The
record's damaged rows (service/store.py check_rows) are restored from a verified index file that holds their very
descriptor (it matches the row's checksum), else left out of the index and reported (`MapIndex.damaged`).
A rebuild builds a new index beside the old one and swaps it in whole, so searches never see one half-built.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import faiss
import numpy as np

from common.fsio import write_atomic
from service import metrics
from service.batching import MicroBatcher
from service.errors import NotReady
from service.store import MapRecord, Store

INDEX_KINDS = ("exact", "hnsw", "ivf")
HNSW_M = 32  # neighbours per node
HNSW_EF_CONSTRUCTION = 80
HNSW_EF_SEARCH = 512  # search breadth: the smallest of the sweep that meets the 1M-place target (benchmarks/service.md)
IVF_MIN_PLACES = 10_000  # below this an IVF map is searched exactly (exact search is already fast there)
IVF_NPROBE = 32  # lists probed, whatever nlist (4 sqrt(n)): meets the 1M-place target (benchmarks/service.md)
IVF_TRAIN_POINTS_PER_LIST = 64  # k-means sample, below FAISS's default 256 to keep a 1M-place build short
SAVE_DUTY_FACTOR = 20  # periodic saves take at most ~1/20 of the time
SIDECAR_FORMAT = "vxp-index/1"
INDEX_FOLDER = "indexes"  # in the store folder

log = logging.getLogger("vxp.service")


class ReadWriteLock:
    """Many searches at once, or one writer (FAISS allows concurrent searches but not a search during an add)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._readers = 0
        self._writing = False

    @contextmanager
    def read(self) -> Iterator[None]:
        with self._cond:
            while self._writing:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                self._cond.notify_all()

    @contextmanager
    def write(self) -> Iterator[None]:
        with self._cond:
            while self._writing or self._readers:
                self._cond.wait()
            self._writing = True
        try:
            yield
        finally:
            with self._cond:
                self._writing = False
                self._cond.notify_all()


def build_index(kind: str, dim: int, ids: np.ndarray, vectors: np.ndarray) -> faiss.IndexIDMap2:
    """A new index of `kind` holding `vectors` under `ids`."""
    if kind == "hnsw":
        inner = faiss.IndexHNSWFlat(dim, HNSW_M)
        inner.hnsw.efConstruction = HNSW_EF_CONSTRUCTION
    elif kind == "ivf" and len(ids) >= IVF_MIN_PLACES:
        # The usual 4 sqrt(n) lists, but at least 39 training points per list (FAISS's k-means minimum).
        nlist = int(min(4 * math.sqrt(len(ids)), len(ids) / 39))
        inner = faiss.IndexIVFFlat(faiss.IndexFlatL2(dim), dim, nlist)
        inner.cp.max_points_per_centroid = IVF_TRAIN_POINTS_PER_LIST
        inner.train(vectors)
    else:
        inner = faiss.IndexFlatL2(dim)
    index = faiss.IndexIDMap2(inner)
    set_search_parameters(index)
    if len(ids):
        index.add_with_ids(vectors, ids)
    return index


def set_search_parameters(index: faiss.IndexIDMap2, ef_search: int = HNSW_EF_SEARCH, nprobe: int = IVF_NPROBE) -> None:
    """The search breadth of an HNSW or IVF index (kept in the saved file, so also re-applied on load: a saved
    index then follows these constants when they change)."""
    inner = faiss.downcast_index(index.index)
    if isinstance(inner, faiss.IndexHNSWFlat):
        inner.hnsw.efSearch = ef_search
    elif isinstance(inner, faiss.IndexIVFFlat):
        inner.nprobe = min(nprobe, inner.nlist)


def index_ids(index: faiss.IndexIDMap2) -> np.ndarray:
    return faiss.vector_to_array(index.id_map).astype(np.int64)


def _is_ivf(index: faiss.IndexIDMap2) -> bool:
    return isinstance(faiss.downcast_index(index.index), faiss.IndexIVFFlat)


def index_path(folder: Path, map_id: int) -> Path:
    """The saved index of map `map_id` in a store's index folder (the store's INDEX_FOLDER)."""
    return folder / f"map_{map_id}.faiss"


def sidecar_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def sidecar(data: np.ndarray, ids: int, kind: str, dim: int) -> bytes:
    """What `check_index_file` verifies an index file by (its SHA-256 and size, kind and width), and its ids' count."""
    return json.dumps({"format": SIDECAR_FORMAT, "sha256": hashlib.sha256(data).hexdigest(), "bytes": int(data.size),
                       "ids": ids, "kind": kind, "dim": dim}, sort_keys=True).encode()


class IndexFileError(Exception):
    """An index file that cannot be trusted; the message says why (the file is rebuilt from the record)."""


def check_index_file(path: Path, kind: str, dim: int) -> faiss.IndexIDMap2:
    """The index saved at `path`, once it matches its sidecar (checksum, size, ids, kind, width) and is an index of
    `kind` over `dim` values; else IndexFileError saying what is wrong. FileNotFoundError if there is no file."""
    data = np.fromfile(path, dtype=np.uint8)
    try:
        meta = json.loads(sidecar_path(path).read_bytes())
    except FileNotFoundError:
        raise IndexFileError("it has no checksum (no sidecar: written before checksums, or torn by a kill)") from None
    except ValueError:
        raise IndexFileError("its sidecar is unreadable") from None
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT:
        raise IndexFileError("its sidecar is not of format " + SIDECAR_FORMAT)
    if meta.get("bytes") != data.size or meta.get("sha256") != hashlib.sha256(data).hexdigest():
        raise IndexFileError(f"it does not match its checksum ({data.size} bytes, the sidecar says {meta.get('bytes')}"
                             " bytes and another SHA-256)")
    if meta.get("kind") != kind or meta.get("dim") != dim:
        raise IndexFileError(f"its sidecar says a {meta.get('kind')} index of width {meta.get('dim')}, the map's is"
                             f" {kind} of width {dim}")
    try:
        # deserialize_index already returns the concrete class; a second downcast wrapper would free it twice.
        index = faiss.deserialize_index(data)
    except RuntimeError as err:
        raise IndexFileError(f"FAISS cannot read it ({str(err).splitlines()[0]})") from None
    wanted = {"exact": (faiss.IndexFlatL2,), "hnsw": (faiss.IndexHNSWFlat,),
              "ivf": (faiss.IndexFlatL2, faiss.IndexIVFFlat)}[kind]
    if not isinstance(index, faiss.IndexIDMap2) or index.d != dim or not isinstance(
            faiss.downcast_index(index.index), wanted):
        raise IndexFileError(f"it is not a {kind} index of width {dim}")
    return index


class MapIndex:
    """The searchable index of one map. Writers (add, remove, rebuild) are serialised; searches run concurrently,
    up to `search_batch` concurrent ones together in one FAISS call (service/batching.py)."""

    def __init__(self, record: MapRecord, store: Store, folder: Path, search_batch: int = 1,
                 batch_window_s: float = 0.0) -> None:
        self.map_id = record.id
        self.name = record.name
        self.kind = record.index_kind
        self.dim = record.descriptor_dim
        self.path = index_path(folder, record.id)
        self._store = store
        self._index: faiss.IndexIDMap2 | None = None  # None until loaded
        self._ids: set[int] = set()
        # Places whose row in the record is damaged (id -> what is wrong), left out of the index until re-uploaded
        # or deleted; and what was found wrong and repaired since start (the index file rebuilt, rows restored).
        self.damaged: dict[int, str] = {}
        self.repairs: list[str] = []
        self._damage_lock = threading.Lock()  # prior searches note damage outside the writer lock
        self._lock = ReadWriteLock()  # guards self._index against searches during an add
        self._writer = threading.Lock()  # one writer at a time; a rebuild holds it while building off-lock
        self._version = 0  # bumped by every change; compared with the saved version
        self._saved_version = 0
        self._trained_size = 0  # places an IVF index was trained on; retrained when the map doubles
        self._retraining = False
        self._next_save = 0.0  # monotonic time before which a periodic save is skipped
        self._searches = MicroBatcher(self._search_batch, search_batch, batch_window_s, f"vxp-search-{record.id}",
                                      lambda n: metrics.BATCH_SIZE.observe(n, stage="search"))

    @property
    def loaded(self) -> bool:
        return self._index is not None

    @property
    def size(self) -> int:
        return len(self._ids)

    def load(self) -> str:
        """Load the saved index if it matches its sidecar and holds the record's intact places, else rebuild it;
        returns 'loaded' or 'rebuilt'. The record's damaged rows are found either way (`damaged`)."""
        with self._writer:
            damaged = self._store.damaged_places(self.map_id, self.dim)
            saved = self._read_saved()
            self.note_damaged(self._restore_from(saved, damaged) if saved is not None else damaged)
            expected = np.setdiff1d(self._store.place_ids(self.map_id), list(self.damaged))
            if saved is not None and np.array_equal(np.sort(index_ids(saved)), expected):
                self._swap(saved)
                self._saved_version = self._version
                return "loaded"
            if saved is not None:
                log.info("index of map %s disagrees with the record; rebuilding", self.name)
            self._rebuild_locked()
            return "rebuilt"

    def _read_saved(self) -> faiss.IndexIDMap2 | None:
        """The saved index, if its file is there and checks (check_index_file); a file that does not is named in a
        warning and in `repairs`, and never served."""
        try:
            index = check_index_file(self.path, self.kind, self.dim)
        except FileNotFoundError:
            return None
        except IndexFileError as err:
            log.warning("index file %s of map %s cannot be trusted: %s; rebuilding it from the record", self.path,
                        self.name, err)
            self.repairs.append(f"{self.path.name}: {err}; rebuilt from the record")
            return None
        set_search_parameters(index)
        return index

    def _restore_from(self, saved: faiss.IndexIDMap2, damaged: dict[int, str]) -> dict[int, str]:
        """Write back the damaged rows of which the verified index file holds the very descriptor (its checksum
        matches the row's; exact and HNSW indexes keep the vectors whole, IVF lists cannot be read back by id);
        returns the rows still damaged."""
        held = set(index_ids(saved).tolist()) if damaged else set()
        left = dict(damaged)
        for place_id in [i for i in damaged if i in held]:
            try:
                vector = saved.reconstruct(place_id)
            except RuntimeError:  # an IVF index keeps no map from ids to its vectors
                break
            if self._store.replace_descriptor(self.map_id, place_id, vector, matching=True):
                log.warning("map %s: place %d restored from the index file %s, whose copy matches its checksum",
                            self.name, place_id, self.path)
                self.repairs.append(f"place {place_id}: descriptor restored from {self.path.name}, whose copy"
                                    " matches the row's checksum")
                del left[place_id]
        return left

    def note_damaged(self, damaged: dict[int, str]) -> None:
        """Record damaged rows of the record found by a check; new ones are named in a warning."""
        with self._damage_lock:
            new = {i: why for i, why in damaged.items() if i not in self.damaged}
            self.damaged = dict(sorted({**self.damaged, **new}.items()))
        if new:
            log.warning("map %s: %d damaged places left out of the index and of queries (%s): upload their files"
                        " again or delete them", self.name, len(new),
                        "; ".join(f"place {i}: {why}" for i, why in new.items()))

    def _forget_damaged(self, place_id: int) -> None:
        """The place was written again or deleted. `damaged` is replaced, never changed in place: readers iterate it
        without the lock."""
        with self._damage_lock:
            self.damaged = {i: why for i, why in self.damaged.items() if i != place_id}

    def rebuild(self) -> None:
        with self._writer:
            self._rebuild_locked()

    def _rebuild_locked(self) -> None:
        ids, vectors, damaged = self._store.descriptors(self.map_id, self.dim)
        self.note_damaged(damaged)
        self._swap(build_index(self.kind, self.dim, ids, vectors))

    def _swap(self, index: faiss.IndexIDMap2) -> None:
        ids = set(index_ids(index).tolist())
        with self._lock.write():
            self._index, self._ids = index, ids
            self._version += 1
        self._trained_size = index.ntotal if _is_ivf(index) else 0

    def add(self, place_id: int, vector: np.ndarray) -> None:
        """Add a committed place. Before the index is loaded this is a no-op: loading reads the record after it."""
        with self._writer:
            self._forget_damaged(place_id)  # a damaged row written again (Retrieval.add_place)
            if self._index is None or place_id in self._ids:
                return  # a rebuild that read the record after the commit already holds it
            with self._lock.write():
                self._index.add_with_ids(vector.reshape(1, -1).astype(np.float32), np.array([place_id], np.int64))
                self._ids.add(place_id)
                self._version += 1
        if self._needs_retraining():
            self._retrain_in_background()

    def remove(self, place_id: int) -> None:
        """Drop a place deleted from the record (exact: in place; HNSW and IVF: a rebuild, swapped in whole)."""
        with self._writer:
            self._forget_damaged(place_id)
            if self._index is None or place_id not in self._ids:
                return
            if self.kind == "exact":
                with self._lock.write():
                    self._index.remove_ids(np.array([place_id], dtype=np.int64))
                    self._ids.discard(place_id)
                    self._version += 1
            else:
                self._rebuild_locked()

    def _needs_retraining(self) -> bool:
        if self.kind != "ivf" or self._retraining:
            return False
        if self._trained_size == 0:
            return self.size >= IVF_MIN_PLACES
        return self.size >= 2 * self._trained_size

    def _retrain_in_background(self) -> None:
        """IVF lists are trained once; when the map has doubled, new lists are trained off the request path."""
        self._retraining = True

        def work() -> None:
            try:
                self.rebuild()
            finally:
                self._retraining = False

        threading.Thread(target=work, name=f"vxp-retrain-{self.map_id}", daemon=True).start()

    def search(self, vector: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances, ids) of the k nearest places; L2 distances (not squared), ids -1 past the map's size."""
        return self._searches.submit((np.asarray(vector, dtype=np.float32).reshape(-1), k))

    def _search_batch(self, queries: list[tuple[np.ndarray, int]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Several searches in one FAISS call, at the largest k asked; each gets its own k back."""
        k = max(k for _, k in queries)
        with self._lock.read():
            if self._index is None:
                raise NotReady(f"the index of map {self.map_id} is still loading; retry in a moment")
            squared, ids = self._index.search(np.stack([v for v, _ in queries]), k)
        distances = np.sqrt(np.maximum(squared, 0))
        return [(distances[i, :k_i], ids[i, :k_i]) for i, (_, k_i) in enumerate(queries)]

    def save_if_changed(self, force: bool = False) -> bool:
        """Write the index atomically if it changed since the last save; True if it wrote.

        A save rewrites the whole index, so after one that took t seconds the next waits SAVE_DUTY_FACTOR * t
        (unless forced, as at shutdown): a large map under constant uploads spends little time saving.
        """
        if not force and time.monotonic() < self._next_save:
            return False
        with self._lock.read():
            if self._index is None or self._version == self._saved_version:
                return False
            version = self._version
            start = time.monotonic()
            data = faiss.serialize_index(self._index)
            ids = int(self._index.ntotal)
        # The file, then its sidecar: a kill between the two leaves a pair that does not match (rebuilt at start).
        write_atomic(self.path, memoryview(data))
        write_atomic(sidecar_path(self.path), sidecar(data, ids, self.kind, self.dim))
        self._saved_version = version
        self._next_save = time.monotonic() + SAVE_DUTY_FACTOR * (time.monotonic() - start)
        return True

    def discard(self) -> None:
        """Forget the index and delete its file (the map was deleted)."""
        with self._writer, self._lock.write():
            self._index, self._ids = None, set()
        self.path.unlink(missing_ok=True)
        sidecar_path(self.path).unlink(missing_ok=True)
        self.close()

    def close(self) -> None:
        """Stop the search batches' worker (later searches run in their callers' threads)."""
        self._searches.close()


def exact_search(query: np.ndarray, ids: np.ndarray, vectors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact L2 top-k over a candidate set (used for searches restricted by a position prior)."""
    distances = np.linalg.norm(vectors - query[None, :], axis=1)
    order = np.argsort(distances, kind="stable")[:k]
    return distances[order], ids[order]
