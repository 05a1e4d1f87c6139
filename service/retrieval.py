"""The retrieval service's operations, independent of HTTP: maps, places, encoding and top-k queries.

A place is written to the SQLite record first (durable on return) and only then added to its map's FAISS index,
so the index can always be rebuilt from the record and never holds a place the record lacks.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import faiss
import numpy as np

from common.fsio import remove_temporaries
from common.manifest import Manifest
from service import metrics
from service.admission import Admission
from service.decoding import DecodePool, ImageFit, decode_cost, decode_upload
from service.encoders import Encoders
from service.errors import BadInput, Conflict, NotFound, NotReady
from service.formats import Decoded, Limits, check_layout
from service.georef import georeferenced_message, move_to_sensor, plainly_georeferenced
from service.index import INDEX_FOLDER, INDEX_KINDS, MapIndex, exact_search
from service.profiles import check_profile, merge, to_encoder_frame
from service.settings import Settings
from service.store import JobProgress, MapRecord, PlaceRecord, Pose, Store, check_map_name, check_pose
from service.timing import stage

log = logging.getLogger("vxp.service")
MODALITIES = ("image", "cloud")
MAX_K = 100


@dataclass(frozen=True)
class Prior:
    """Restrict a query to places within `radius` metres of (northing, easting)."""

    northing: float
    easting: float
    radius: float


@dataclass(frozen=True)
class Hit:
    place: PlaceRecord
    distance: float


@dataclass(frozen=True)
class Sensing:
    """How one upload is read and placed before encoding: the layout of a headerless point file, the sensor
    profile (service/profiles.py) and, for a georeferenced cloud, the sensor's pose in the cloud's coordinates
    (service/georef.py: all of northing, easting, height, yaw)."""

    point_layout: str = "auto"
    profile: dict[str, Any] = field(default_factory=dict)
    origin: Pose | None = None

    @classmethod
    def of(cls, record: MapRecord | None, point_layout: str | None = None, profile: dict[str, Any] | None = None,
           origin: Pose | None = None) -> Sensing:
        """A request's settings over its map's: a given layout or profile part replaces the map's."""
        if point_layout is not None:
            check_layout(point_layout)
        base_layout, base_profile = (record.point_layout, record.profile) if record else ("auto", {})
        return cls(point_layout or base_layout, merge(base_profile, check_profile(profile or {})), origin)


def content_hash(data: bytes, pose: Pose, sensing: Sensing | None = None) -> str:
    """sha256 of the file's bytes and its pose, and of a declared layout or profile when there is one: the same
    file at the same pose, read the same way, is the same place."""
    digest = hashlib.sha256(data)
    digest.update(json.dumps([pose.northing, pose.easting, pose.height, pose.yaw]).encode())
    if sensing is not None and (sensing.point_layout != "auto" or sensing.profile):
        digest.update(json.dumps([sensing.point_layout, sensing.profile], sort_keys=True).encode())
    return digest.hexdigest()


def image_fit(manifest: Manifest, profile: dict[str, Any], draft: bool = True) -> ImageFit:
    """How an uploaded image becomes this image encoder's input: the training camera's view of it, at the encoder's
    size; `draft`: a JPEG may be decoded at a reduced DCT scale that still fills that input (jpeg_draft)."""
    encoder = manifest.image_encoder
    return ImageFit(encoder.width, encoder.height, manifest.camera, profile, draft)


def encoder_cloud(decoded: Decoded, manifest: Manifest, sensing: Sensing, name: str = "file") -> np.ndarray:
    """A decoded cloud as the cloud encoder's input, in the encoder's LiDAR frame: a georeferenced cloud moved by the
    sensor's pose (georef.move_to_sensor; the pose defines that frame itself), else the cloud as decoded, refused
    when plainly georeferenced, moved by the profile's lidar_to_encoder."""
    if sensing.origin is not None:
        return move_to_sensor(decoded, sensing.origin, manifest.cloud_encoder.point_cloud_range, name,
                              sensing.profile.get("virtual_lidar"))
    if plainly_georeferenced(decoded.array, manifest.cloud_encoder.point_cloud_range):
        raise BadInput(georeferenced_message(name))
    return to_encoder_frame(np.ascontiguousarray(decoded.array, dtype=np.float32), sensing.profile)


class Retrieval:
    """Owns the record, the encoders and one index per map; every method is safe to call from many threads."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.limits = Limits(settings.max_points, settings.max_image_pixels)
        # Decodes run in worker processes, as many at once as the workers and the memory budget allow.
        self.decodes = Admission(settings.decode_budget_bytes, settings.decode_workers or None,
                                 settings.decode_wait_seconds, "VXP_DECODE_BUDGET_BYTES")
        self.encoders = Encoders(settings.artifacts, settings.threads, settings.image_batch,
                                 settings.batch_window_ms / 1e3, settings.onnx_spinning, settings.image_encoder)
        faiss.omp_set_num_threads(settings.threads)
        self.store = Store(settings.store)
        self.index_folder = settings.store / INDEX_FOLDER
        self.index_folder.mkdir(exist_ok=True)
        remove_temporaries(self.index_folder)  # the store lock is held: no other writer can own them
        self._indexes: dict[int, MapIndex] = {}
        self._indexes_lock = threading.Lock()
        self._save_failing = False  # the last save_indexes failed (logged once until one succeeds)
        self.ready = threading.Event()
        for record in self.store.list_maps():
            self._indexes[record.id] = self._new_index(record)
        self.pool = DecodePool(settings.decode_workers, settings.decode_seconds, settings.decode_memory_bytes)

    @property
    def model_hash(self) -> str:
        return self.encoders.model_hash

    @property
    def dim(self) -> int:
        return self.encoders.manifest.descriptor_dim

    def load_indexes(self) -> None:
        """Load (or rebuild from the record) every map's index."""
        for record in self.store.list_maps():
            index = self.index_of(record)
            outcome = index.load()
            log.info("map %s: index %s with %d places", record.name, outcome, index.size)
            metrics.INDEX_SIZE.set(index.size, map=record.name)

    def save_indexes(self, force: bool = False) -> None:
        """Write back the indexes that changed. A failed save (a full disk, say) is logged, not raised: the index is
        derived data, the record has every place, and a later save (or the next start's rebuild) catches up."""
        with self._indexes_lock:
            indexes = list(self._indexes.values())
        failures, wrote = [], False
        for index in indexes:
            try:
                wrote = index.save_if_changed(force) or wrote
            except (OSError, RuntimeError) as err:  # a full disk; FAISS's own errors
                failures.append(f"{index.path.name}: {err}")
        if failures:
            if not self._save_failing:
                log.error("saving the indexes failed (retried at each save; logged once until one succeeds): %s",
                          "; ".join(failures))
            self._save_failing = True
        elif wrote and self._save_failing:
            log.warning("saving the indexes succeeds again")
            self._save_failing = False

    def _new_index(self, record: MapRecord) -> MapIndex:
        return MapIndex(record, self.store, self.index_folder, self.settings.search_batch,
                        self.settings.batch_window_ms / 1e3)

    def close(self) -> None:
        self.save_indexes(force=True)
        with self._indexes_lock:
            indexes = list(self._indexes.values())
        for index in indexes:
            index.close()
        self.encoders.close()
        self.pool.close()
        self.store.close()

    # --- maps -------------------------------------------------------------------------------------------------

    def create_map(self, name: str, modality: str, index_kind: str, point_layout: str = "auto",
                   profile: dict[str, Any] | None = None) -> MapRecord:
        if modality not in MODALITIES:
            raise BadInput(f"modality {modality!r} is not one of {list(MODALITIES)}")
        if index_kind not in INDEX_KINDS:
            raise BadInput(f"index kind {index_kind!r} is not one of {list(INDEX_KINDS)}")
        record = self.store.create_map(name, modality, index_kind, self.model_hash, self.dim,
                                       check_layout(point_layout), check_profile(profile or {}))
        index = self._new_index(record)
        index.load()
        with self._indexes_lock:
            self._indexes[record.id] = index
        return record

    def get_map(self, name: str) -> MapRecord:
        return self.store.get_map(check_map_name(name))

    def index_of(self, record: MapRecord) -> MapIndex:
        with self._indexes_lock:
            index = self._indexes.get(record.id)
        if index is None:
            raise NotFound(f"map {record.name!r} was deleted")
        return index

    def delete_map(self, name: str) -> None:
        record = self.get_map(name)
        self.store.delete_map(record.id)
        with self._indexes_lock:
            index = self._indexes.pop(record.id)
        index.discard()
        metrics.INDEX_SIZE.remove(map=record.name)

    def check_model(self, record: MapRecord) -> None:
        if record.model_hash != self.model_hash:
            raise Conflict(
                f"map {record.name!r} was filled by model {record.model_hash[:12]}, the loaded artifacts are model"
                f" {self.model_hash[:12]}: its descriptors are not comparable; create a new map and upload again"
            )

    # --- places -----------------------------------------------------------------------------------------------

    def decode(self, data: bytes, name: str = "file", sensing: Sensing | None = None, patient: bool = False
               ) -> Decoded:
        """An upload as an array, decoded in a worker process (service/decoding.py) once the decode budget admits
        its estimated cost (waiting a bounded time, then 503; `patient`: as long as it takes); an image comes back
        as the image encoder's input (image_fit)."""
        sensing = sensing or Sensing()
        fit = image_fit(self.encoders.manifest, sensing.profile, self.settings.jpeg_draft)
        with self.decodes.admit(decode_cost(data, fit), f"decoding {name}", patient), stage("decode"):
            return self.pool.run(decode_upload, data, self.limits, name, sensing.point_layout, fit, name=name)

    def encode(self, decoded: Decoded, sensing: Sensing | None = None, name: str = "file") -> np.ndarray:
        """The descriptor of an upload as `decode` gives it (an image already the encoder's input), once its
        sensing is applied: a cloud moved into the encoder's LiDAR frame (by the sensor's pose when it is
        georeferenced, else by the profile's lidar_to_encoder)."""
        sensing = sensing or Sensing()
        manifest = self.encoders.manifest
        if decoded.modality == "image":
            with stage("encode"):
                descriptor, seconds = self.encoders.encode_image(decoded.array)
        else:
            with stage("decode"):
                points = encoder_cloud(decoded, manifest, sensing, name)
            with stage("encode"):
                descriptor, seconds = self.encoders.encode_cloud(points)
        metrics.ENCODE_SECONDS.observe(seconds, modality=decoded.modality)
        return descriptor

    def add_place(
        self, record: MapRecord, data: bytes, pose: Pose, tags: dict[str, str], name: str = "file",
        sensing: Sensing | None = None, job: JobProgress | None = None,
    ) -> tuple[PlaceRecord, bool]:
        """Decode, encode and durably record one place; returns it and whether it is new (not a duplicate).
        `sensing` defaults to the map's layout and profile; `job`: the progress of the bulk job adding it, written
        with the place (service/store.py add_place). Writes (admin uploads, bulk jobs' rows) wait for room in the
        decode budget rather than fail for a busy moment."""
        self.check_model(record)
        check_pose(pose)
        sensing = sensing or Sensing.of(record)
        decoded = self.decode(data, name, sensing, patient=True)
        if decoded.modality != record.modality:
            raise BadInput(
                f"map {record.name!r} holds {record.modality} places; {name} is {decoded.format.upper()},"
                f" {'an image' if decoded.modality == 'image' else 'a point cloud'}"
            )
        digest = content_hash(data, pose, sensing)
        index = self.index_of(record)
        existing = self.store.find_place(record.id, digest)
        if existing is not None and existing.id not in index.damaged:
            return existing, False  # a retried or resumed upload: no need to encode it again
        descriptor = self.encode(decoded, sensing, name)
        if existing is not None:  # the file of a damaged place, uploaded again: its row is repaired
            self.store.replace_descriptor(record.id, existing.id, descriptor)
            place, created = existing, False
            log.warning("map %s: place %d repaired from its file, uploaded again", record.name, existing.id)
        else:
            place, created = self.store.add_place(record.id, digest, pose, tags, descriptor, job)
        index.add(place.id, descriptor)
        metrics.INDEX_SIZE.set(index.size, map=record.name)
        return place, created

    def delete_place(self, record: MapRecord, place_id: int) -> None:
        self.store.delete_place(record.id, place_id)
        index = self.index_of(record)
        index.remove(place_id)
        metrics.INDEX_SIZE.set(index.size, map=record.name)

    # --- queries ----------------------------------------------------------------------------------------------

    def check_descriptor(self, values: list[float]) -> np.ndarray:
        descriptor = np.asarray(values, dtype=np.float32)
        if descriptor.shape != (self.dim,):
            raise BadInput(f"the descriptor has {descriptor.size} values; this model's descriptors have {self.dim}")
        if not np.isfinite(descriptor).all():
            raise BadInput("the descriptor has NaN or infinite values")
        return descriptor

    def query(self, record: MapRecord, descriptor: np.ndarray, k: int, prior: Prior | None) -> list[Hit]:
        """The k places of the map nearest to `descriptor` (L2), nearest first, optionally within a prior."""
        self.check_model(record)
        if not 1 <= k <= MAX_K:
            raise BadInput(f"k must be between 1 and {MAX_K}, got {k}")
        index = self.index_of(record)
        if not index.loaded:
            raise NotReady(f"the index of map {record.name!r} is still loading; retry in a moment")
        with stage("search"):
            start = time.perf_counter()
            if prior is None:
                distances, ids = index.search(descriptor, k)
            else:
                distances, ids = self._prior_search(record, descriptor, k, prior)
            metrics.SEARCH_SECONDS.observe(time.perf_counter() - start, kind="prior" if prior else record.index_kind)
            found = [(float(d), int(i)) for d, i in zip(distances, ids) if i >= 0]
            places = self.store.places_by_id(record.id, [i for _, i in found])
        # A place deleted between the search and this read is dropped rather than returned half-known.
        return [Hit(places[i], d) for d, i in found if i in places]

    def _prior_search(
        self, record: MapRecord, descriptor: np.ndarray, k: int, prior: Prior
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact search over the places inside the prior circle (exact whatever the index kind, so HNSW's
        weakness with restrictive filters does not apply)."""
        for name in ("northing", "easting", "radius"):
            if not math.isfinite(getattr(prior, name)):
                raise BadInput(f"prior {name} must be a finite number")
        if prior.radius <= 0:
            raise BadInput(f"prior radius must be positive, got {prior.radius}")
        candidates = self.store.ids_within(record.id, prior.northing, prior.easting, prior.radius)
        ids, vectors, damaged = self.store.descriptors(record.id, self.dim, only=candidates)
        self.index_of(record).note_damaged(damaged)  # the answer names them (QueryOut.damaged_places)
        return exact_search(descriptor, ids, vectors, k)
