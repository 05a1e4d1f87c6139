"""The durable record: maps, places and their descriptors, and bulk jobs, in SQLite.

WAL mode with synchronous=FULL: a committed transaction is on disk before `commit` returns, so a place is
acknowledged only once it survives a kill. The FAISS indexes are derived from this record (service/index.py).
Each thread gets its own connection (FastAPI runs plain `def` endpoints in a thread pool); writes are
serialised by one lock so they never wait on SQLite's busy handler.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sqlite3
import threading
import time
import zlib
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from common.fsio import FolderInUse, FolderLock
from service.errors import BadInput, ConfigError, Conflict, NotFound

log = logging.getLogger("vxp.service")

# The schema is versioned in `PRAGMA user_version`. Version 1 is the schema of the first release (which left
# user_version at 0); each later version is one migration, applied in order. A new store runs them all, so a fresh
# store and a migrated one are the same by construction. Never edit a released step: add one.
SCHEMA_V1 = """
CREATE TABLE IF NOT EXISTS maps (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    modality TEXT NOT NULL CHECK (modality IN ('image', 'cloud')),
    index_kind TEXT NOT NULL CHECK (index_kind IN ('exact', 'hnsw', 'ivf')),
    model_hash TEXT NOT NULL,
    descriptor_dim INTEGER NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS places (
    -- AUTOINCREMENT: ids are never reused, so an index holding the same ids as the record holds the same places.
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    map_id INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    content_hash TEXT NOT NULL,
    northing REAL NOT NULL,
    easting REAL NOT NULL,
    height REAL,
    yaw REAL,
    timestamp REAL,
    tags TEXT NOT NULL,
    descriptor BLOB NOT NULL,
    created_at REAL NOT NULL,
    UNIQUE (map_id, content_hash)
);
CREATE INDEX IF NOT EXISTS places_position ON places (map_id, northing, easting);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    map_id INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    archive TEXT NOT NULL,
    status TEXT NOT NULL,
    total INTEGER NOT NULL,
    processed INTEGER NOT NULL DEFAULT 0,
    added INTEGER NOT NULL DEFAULT 0,
    existing INTEGER NOT NULL DEFAULT 0,
    failed INTEGER NOT NULL DEFAULT 0,
    errors TEXT NOT NULL DEFAULT '[]',
    starts INTEGER NOT NULL DEFAULT 0,
    created_at REAL NOT NULL,
    finished_at REAL
);
"""
# MIGRATIONS[k] takes a store from version k + 1 to version k + 2.
MIGRATIONS = (
    # 1 -> 2: a map's point layout and sensor profile (service/profiles.py); a job's kind (service/jobs.py).
    """
    ALTER TABLE maps ADD COLUMN point_layout TEXT NOT NULL DEFAULT 'auto';
    ALTER TABLE maps ADD COLUMN profile TEXT NOT NULL DEFAULT '{}';
    ALTER TABLE jobs ADD COLUMN kind TEXT NOT NULL DEFAULT 'places';
    """,
    # 2 -> 3: each descriptor's checksum (`descriptor_checksum`), so a damaged row is found; the job that added a
    # place, so a job's counts are read from the record after restarts; jobs keep their record (and the map's name)
    # when their map is deleted: the table is rebuilt without the cascading foreign key; a job's starts in a row that
    # made no progress (`stalled_starts`), so a job that brings the service down on every start ends failed.
    """
    ALTER TABLE places ADD COLUMN descriptor_checksum INTEGER NOT NULL DEFAULT 0;
    UPDATE places SET descriptor_checksum = vxp_descriptor_checksum(content_hash, descriptor);
    ALTER TABLE places ADD COLUMN job_id TEXT;
    CREATE INDEX places_job ON places (job_id) WHERE job_id IS NOT NULL;
    CREATE TABLE jobs_v3 (
        id TEXT PRIMARY KEY,
        map_id INTEGER NOT NULL,
        map_name TEXT NOT NULL,
        archive TEXT NOT NULL,
        status TEXT NOT NULL,
        total INTEGER NOT NULL,
        processed INTEGER NOT NULL DEFAULT 0,
        added INTEGER NOT NULL DEFAULT 0,
        existing INTEGER NOT NULL DEFAULT 0,
        failed INTEGER NOT NULL DEFAULT 0,
        errors TEXT NOT NULL DEFAULT '[]',
        starts INTEGER NOT NULL DEFAULT 0,
        created_at REAL NOT NULL,
        finished_at REAL,
        kind TEXT NOT NULL DEFAULT 'places',
        stalled_starts INTEGER NOT NULL DEFAULT 0
    );
    INSERT INTO jobs_v3 (id, map_id, map_name, archive, status, total, processed, added, existing, failed, errors,
        starts, created_at, finished_at, kind)
        SELECT jobs.id, jobs.map_id, COALESCE(maps.name, 'map ' || jobs.map_id), jobs.archive, jobs.status,
        jobs.total, jobs.processed, jobs.added, jobs.existing, jobs.failed, jobs.errors, jobs.starts,
        jobs.created_at, jobs.finished_at, jobs.kind FROM jobs LEFT JOIN maps ON maps.id = jobs.map_id;
    DROP TABLE jobs;
    ALTER TABLE jobs_v3 RENAME TO jobs;
    CREATE INDEX jobs_map ON jobs (map_id)
    """,
)
SCHEMA_VERSION = 1 + len(MIGRATIONS)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class MapRecord:
    id: int
    name: str
    modality: str
    index_kind: str
    model_hash: str
    descriptor_dim: int
    created_at: float
    point_layout: str  # the default layout of the map's headerless point files (service/formats.py)
    profile: dict[str, Any]  # the sensor setup its places come from (service/profiles.py), as stored
    size: int


@dataclass(frozen=True)
class Pose:
    northing: float
    easting: float
    height: float | None = None
    yaw: float | None = None
    timestamp: float | None = None


# Northing, easting and height beyond this many metres are refused: projected coordinates reach ~1e7 m (UTM's
# false northing), so larger values are garbage (1e308 passed as finite and broke every distance computed from it).
MAX_COORDINATE_M = 1e7


def check_pose(pose: Pose, prefix: str = "") -> Pose:
    """The pose, if each of its values that is given is finite and its northing, easting and height lie within
    MAX_COORDINATE_M; else BadInput naming the value (`prefix` before its name: the form field's)."""
    for name in ("northing", "easting", "height", "yaw", "timestamp"):
        value = getattr(pose, name)
        if value is not None and not math.isfinite(value):
            raise BadInput(f"{prefix}{name} must be a finite number, got {value}")
        if value is not None and name in ("northing", "easting", "height") and abs(value) > MAX_COORDINATE_M:
            raise BadInput(f"{prefix}{name} {value:g} is beyond the {MAX_COORDINATE_M:g} m a coordinate may reach")
    return pose


@dataclass(frozen=True)
class PlaceRecord:
    id: int
    map_id: int
    content_hash: str
    pose: Pose
    tags: dict[str, str]
    created_at: float
    job_id: str | None = None  # the bulk job that added it, if one did


@dataclass(frozen=True)
class JobRecord:
    id: str
    map_id: int
    map_name: str  # kept when the map is deleted
    archive: str
    status: str  # one of UNFINISHED or FINISHED
    total: int
    processed: int
    added: int
    existing: int
    failed: int
    errors: list[dict[str, Any]]
    starts: int
    created_at: float
    finished_at: float | None
    kind: str  # 'places' (files + places.csv) or 'georeferenced' (tiles + trajectory.csv)
    stalled_starts: int  # starts in a row that ended (the process died) before the job recorded progress


UNFINISHED = ("queued", "running")  # a job the runner resumes at start
FINISHED = ("done", "failed", "cancelled", "map deleted")


@dataclass(frozen=True)
class JobProgress:
    """A job's counts once its first `processed` rows are done (in archive order), written to its record with the
    place a row adds, in one transaction: a resumed job goes on from `processed` and counts no row twice."""

    job_id: str
    processed: int
    added: int
    existing: int
    failed: int
    errors: list[dict[str, Any]]

    def after(self, outcome: str) -> JobProgress:
        """The counts after one more row with this outcome ('added', 'existing' or 'failed')."""
        counts = {"added": self.added, "existing": self.existing, "failed": self.failed}
        counts[outcome] += 1
        return JobProgress(self.job_id, self.processed + 1, errors=self.errors, **counts)


def check_map_name(name: str) -> str:
    if not _NAME.match(name):
        raise BadInput(
            f"map name {name!r} is invalid: use 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit"
        )
    return name


def descriptor_checksum(content_hash: str, blob: bytes) -> int:
    """CRC-32 of a place's content hash and descriptor bytes: a damaged blob, or one moved to another row, no
    longer matches the checksum stored beside it."""
    return zlib.crc32(blob, zlib.crc32(content_hash.encode()))


def _connect(path: Path) -> sqlite3.Connection:
    """A connection in autocommit mode (transactions are explicit), with the SQL functions the migrations use."""
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=30)
    conn.create_function("vxp_descriptor_checksum", 2, descriptor_checksum, deterministic=True)
    return conn


def schema_version(conn: sqlite3.Connection) -> int:
    """The store's schema version: user_version, or 1 for a store of the first release (tables, user_version 0);
    0 for an empty database."""
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version == 0 and conn.execute("SELECT 1 FROM sqlite_master WHERE name = 'maps'").fetchone():
        return 1
    return version


def migrate(conn: sqlite3.Connection, path: Path) -> None:
    """Bring the store to SCHEMA_VERSION, one transaction per step. An existing store is first copied to
    `vxp.sqlite3.vN.bak` (N its version), so the previous release can still be run on its data."""
    version = schema_version(conn)
    if version > SCHEMA_VERSION:
        raise ConfigError(f"the store {path} has schema version {version}; this VXP reads versions up to"
                          f" {SCHEMA_VERSION}: upgrade VXP, or give it another store folder")
    if 0 < version < SCHEMA_VERSION:
        backup = path.with_name(f"{path.name}.v{version}.bak")
        if not backup.exists():
            with closing(sqlite3.connect(backup)) as target:
                conn.backup(target)
        log.info("migrating the store %s from schema version %d to %d (backup: %s)", path, version,
                 SCHEMA_VERSION, backup.name)
    steps = [SCHEMA_V1, *MIGRATIONS]
    for target in range(max(version, 0) + 1, SCHEMA_VERSION + 1):
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statement in steps[target - 1].split(";"):
                if statement.strip():
                    conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {target}")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")


class StoreLock(FolderLock):
    """An exclusive lock on a store folder, held while a service uses it.

    SQLite would cope with two services on one store, but their index files would not: each rewrites
    `indexes/map_N.faiss` from its own memory. A second service (another process, or a second app in this one)
    is refused with a message naming the holder.
    """

    def __init__(self, folder: Path) -> None:
        try:
            super().__init__(folder)
        except FolderInUse as err:
            raise ConfigError(f"the store {folder} is in use by another VXP service (pid {err.holder});"
                              " give each service its own store folder") from None


class Store:
    """The SQLite record in `folder/vxp.sqlite3`, locked to this instance (`StoreLock`) until `close`."""

    def __init__(self, folder: Path) -> None:
        self._lock = StoreLock(folder)
        self.path = folder / "vxp.sqlite3"
        self._local = threading.local()
        self._write_lock = threading.Lock()
        self._connections: dict[threading.Thread, sqlite3.Connection] = {}
        self._connections_lock = threading.Lock()
        try:
            migrate(self._conn(), self.path)
        except sqlite3.DatabaseError as err:  # not an SQLite file, or a damaged one: a named error, not a trace
            self.close()
            raise ConfigError(f"the store's record {self.path} cannot be read ({err}): `vxp store check"
                              f" {self.path.parent}` says what is damaged; restore it from a backup, or move it away"
                              " to start an empty store") from None

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = _connect(self.path)  # transactions: BEGIN IMMEDIATE ... COMMIT in `_write`
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.row_factory = sqlite3.Row
            self._local.conn = conn
            with self._connections_lock:
                # A thread that ended (FastAPI's pool ends idle ones and starts new ones) no longer needs its own.
                for thread in [t for t in self._connections if not t.is_alive()]:
                    self._connections.pop(thread).close()
                self._connections[threading.current_thread()] = conn
        return conn

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; durable on disk once the block exits without an exception."""
        with self._write_lock:
            conn = self._conn()
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
                conn.execute("COMMIT")
            except BaseException:
                # A COMMIT that fails (SQLITE_FULL: a full disk) may leave the transaction open, which would refuse
                # every later write on this connection; one SQLite rolled back itself needs no ROLLBACK.
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise

    def close(self) -> None:
        with self._connections_lock:
            for conn in self._connections.values():
                conn.close()
            self._connections.clear()
        self._local = threading.local()
        self._lock.release()

    # --- maps -------------------------------------------------------------------------------------------------

    def create_map(
        self, name: str, modality: str, index_kind: str, model_hash: str, dim: int, point_layout: str = "auto",
        profile: dict[str, Any] | None = None,
    ) -> MapRecord:
        check_map_name(name)
        with self._write() as conn:
            try:
                conn.execute(
                    "INSERT INTO maps (name, modality, index_kind, model_hash, descriptor_dim, created_at,"
                    " point_layout, profile) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (name, modality, index_kind, model_hash, dim, time.time(), point_layout,
                     json.dumps(profile or {}, sort_keys=True)),
                )
            except sqlite3.IntegrityError:
                raise Conflict(f"map {name!r} already exists") from None
        return self.get_map(name)

    def list_maps(self) -> list[MapRecord]:
        rows = self._conn().execute(
            "SELECT maps.*, (SELECT COUNT(*) FROM places WHERE map_id = maps.id) AS size FROM maps ORDER BY name"
        )
        return [_map(row) for row in rows]

    def get_map(self, name: str) -> MapRecord:
        row = self._conn().execute(
            "SELECT maps.*, (SELECT COUNT(*) FROM places WHERE map_id = maps.id) AS size FROM maps WHERE name = ?",
            (name,),
        ).fetchone()
        if row is None:
            raise NotFound(f"map {name!r} does not exist")
        return _map(row)

    def map_name(self, map_id: int) -> str:
        row = self._conn().execute("SELECT name FROM maps WHERE id = ?", (map_id,)).fetchone()
        if row is None:
            raise NotFound(f"map {map_id} does not exist")
        return row[0]

    def delete_map(self, map_id: int) -> None:
        """Delete the map and its places; its jobs keep their record, and an unfinished one ends 'map deleted'."""
        with self._write() as conn:
            conn.execute("DELETE FROM maps WHERE id = ?", (map_id,))
            conn.execute("UPDATE jobs SET status = 'map deleted', finished_at = ? WHERE map_id = ?"
                         " AND status IN ('queued', 'running')", (time.time(), map_id))

    # --- places -----------------------------------------------------------------------------------------------

    def add_place(
        self, map_id: int, content_hash: str, pose: Pose, tags: dict[str, str], descriptor: np.ndarray,
        job: JobProgress | None = None,
    ) -> tuple[PlaceRecord, bool]:
        """Insert a place (durable on return); the same content hash in the same map returns the existing one. A
        place a job adds records the job, and the job's progress (`job`, its counts with this place added) is written
        in the same transaction."""
        blob = np.asarray(descriptor, dtype="<f4").tobytes()
        job_id = job.job_id if job else None
        with self._write() as conn:
            if conn.execute("SELECT 1 FROM maps WHERE id = ?", (map_id,)).fetchone() is None:
                raise NotFound(f"map {map_id} was deleted")
            cursor = conn.execute(
                "INSERT INTO places (map_id, content_hash, northing, easting, height, yaw, timestamp, tags,"
                " descriptor, descriptor_checksum, job_id, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT (map_id, content_hash) DO NOTHING",
                (map_id, content_hash, pose.northing, pose.easting, pose.height, pose.yaw, pose.timestamp,
                 json.dumps(tags, sort_keys=True), blob, descriptor_checksum(content_hash, blob), job_id,
                 time.time()),
            )
            created = cursor.rowcount == 1
            if created and job is not None:
                _write_progress(conn, job)
            row = conn.execute(
                f"SELECT {_PLACE_COLUMNS} FROM places WHERE map_id = ? AND content_hash = ?", (map_id, content_hash)
            ).fetchone()
        return _place(row), created

    def find_place(self, map_id: int, content_hash: str) -> PlaceRecord | None:
        row = self._conn().execute(
            f"SELECT {_PLACE_COLUMNS} FROM places WHERE map_id = ? AND content_hash = ?", (map_id, content_hash)
        ).fetchone()
        return None if row is None else _place(row)

    def get_place(self, map_id: int, place_id: int) -> PlaceRecord:
        row = self._conn().execute(
            f"SELECT {_PLACE_COLUMNS} FROM places WHERE map_id = ? AND id = ?", (map_id, place_id)
        ).fetchone()
        if row is None:
            raise NotFound(f"place {place_id} does not exist in this map")
        return _place(row)

    def list_places(self, map_id: int, offset: int, limit: int) -> list[PlaceRecord]:
        rows = self._conn().execute(
            f"SELECT {_PLACE_COLUMNS} FROM places WHERE map_id = ? ORDER BY id LIMIT ? OFFSET ?",
            (map_id, limit, offset),
        )
        return [_place(row) for row in rows]

    def places_by_id(self, map_id: int, ids: list[int]) -> dict[int, PlaceRecord]:
        if not ids:
            return {}
        marks = ",".join("?" * len(ids))
        rows = self._conn().execute(
            f"SELECT {_PLACE_COLUMNS} FROM places WHERE map_id = ? AND id IN ({marks})", (map_id, *ids)
        )
        return {row["id"]: _place(row) for row in rows}

    def delete_place(self, map_id: int, place_id: int) -> None:
        with self._write() as conn:
            cursor = conn.execute("DELETE FROM places WHERE map_id = ? AND id = ?", (map_id, place_id))
            if cursor.rowcount == 0:
                raise NotFound(f"place {place_id} does not exist in this map")

    def place_ids(self, map_id: int) -> np.ndarray:
        rows = self._conn().execute("SELECT id FROM places WHERE map_id = ? ORDER BY id", (map_id,))
        return np.fromiter((row[0] for row in rows), dtype=np.int64)

    def descriptors(self, map_id: int, dim: int, only: np.ndarray | None = None) -> Descriptors:
        """The intact descriptors of a map's places (all, or those in `only`), in id order, and the damaged rows
        (service/store.py check_rows), which are never returned as data."""
        if only is None:
            rows = self._conn().execute(f"SELECT {_CHECKED_COLUMNS} FROM places WHERE map_id = ? ORDER BY id",
                                        (map_id,))
        else:
            rows = self._conn().execute(
                f"SELECT {_CHECKED_COLUMNS} FROM places WHERE map_id = ? AND id IN (SELECT value FROM json_each(?))"
                " ORDER BY id",
                (map_id, json.dumps(only.tolist())),
            )
        return check_rows(rows.fetchall(), dim)

    def damaged_places(self, map_id: int, dim: int) -> dict[int, str]:
        return damaged_places(self._conn(), map_id, dim)

    def replace_descriptor(self, map_id: int, place_id: int, descriptor: np.ndarray, matching: bool = False) -> bool:
        """Write a place's descriptor again: with a new checksum (the repair by a new upload of the place's file, which
        gives the same content hash), or, `matching`, only if it is the descriptor the row's checksum was made of (a
        copy from a verified index file) and finite. True if it was written."""
        blob = np.asarray(descriptor, dtype="<f4").tobytes()
        with self._write() as conn:
            row = conn.execute("SELECT content_hash, descriptor_checksum FROM places WHERE map_id = ? AND id = ?",
                               (map_id, place_id)).fetchone()
            if row is None:
                raise NotFound(f"place {place_id} does not exist in this map")
            checksum = descriptor_checksum(row[0], blob)
            if matching and (checksum != row[1] or not np.isfinite(descriptor).all()):
                return False
            conn.execute("UPDATE places SET descriptor = ?, descriptor_checksum = ? WHERE id = ?",
                         (blob, checksum, place_id))
        return True

    def ids_within(self, map_id: int, northing: float, easting: float, radius: float) -> np.ndarray:
        """Ids of the places within `radius` metres of (northing, easting): a box query, then the exact circle."""
        rows = self._conn().execute(
            "SELECT id, northing, easting FROM places WHERE map_id = ? AND northing BETWEEN ? AND ?"
            " AND easting BETWEEN ? AND ?",
            (map_id, northing - radius, northing + radius, easting - radius, easting + radius),
        ).fetchall()
        if not rows:
            return np.zeros(0, dtype=np.int64)
        table = np.array([tuple(row) for row in rows], dtype=np.float64)
        near = np.hypot(table[:, 1] - northing, table[:, 2] - easting) <= radius
        return table[near, 0].astype(np.int64)

    # --- jobs -------------------------------------------------------------------------------------------------

    def create_job(self, job_id: str, map_id: int, archive: str, total: int, kind: str = "places") -> JobRecord:
        with self._write() as conn:
            conn.execute(
                "INSERT INTO jobs (id, map_id, map_name, archive, status, total, created_at, kind)"
                " SELECT ?, id, name, ?, 'queued', ?, ?, ? FROM maps WHERE id = ?",
                (job_id, archive, total, time.time(), kind, map_id),
            )
        return self.get_job(job_id)

    def start_job(self, job_id: str) -> JobRecord | None:
        """Count one more start of an unfinished job (status running); None if it is finished (cancelled, say)."""
        with self._write() as conn:
            cursor = conn.execute(
                "UPDATE jobs SET status = 'running', starts = starts + 1, stalled_starts = stalled_starts + 1"
                f" WHERE id = ? AND status IN {UNFINISHED}", (job_id,))
        return self.get_job(job_id) if cursor.rowcount else None

    def record_progress(self, progress: JobProgress) -> None:
        """Write a job's counts (whatever its status: a row that ends after a cancel still counts)."""
        with self._write() as conn:
            _write_progress(conn, progress)

    def unstall_job(self, job_id: str, stalled_starts: int) -> None:
        """Set back the stalled starts of a job stopped cleanly before it made progress (that start did not fail)."""
        with self._write() as conn:
            conn.execute("UPDATE jobs SET stalled_starts = ? WHERE id = ?", (stalled_starts, job_id))

    def finish_job(self, job_id: str, status: str, error: str | None = None) -> bool:
        """End an unfinished job with `status` (one of FINISHED), adding a job-wide error if given; False if it had
        ended already (cancelled, or its map deleted, meanwhile)."""
        with self._write() as conn:
            row = conn.execute(f"SELECT errors FROM jobs WHERE id = ? AND status IN {UNFINISHED}",
                               (job_id,)).fetchone()
            if row is None:
                return False
            errors = json.loads(row[0]) + ([{"line": 0, "file": "", "error": error}] if error else [])
            conn.execute("UPDATE jobs SET status = ?, errors = ?, finished_at = ? WHERE id = ?",
                         (status, json.dumps(errors), time.time(), job_id))
        return True

    def get_job(self, job_id: str) -> JobRecord:
        row = self._conn().execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise NotFound(f"job {job_id!r} does not exist")
        return _job(row)

    def list_jobs(self, map_name: str | None, statuses: tuple[str, ...], offset: int,
                  limit: int) -> tuple[list[JobRecord], int]:
        """Jobs newest first, of one map (by name, deleted maps included) and of the given statuses (all if none);
        and how many match in all."""
        where, values = ["1"], []
        if map_name is not None:
            where.append("map_name = ?")
            values.append(map_name)
        if statuses:
            where.append(f"status IN ({','.join('?' * len(statuses))})")
            values += statuses
        condition = " AND ".join(where)
        conn = self._conn()
        total = conn.execute(f"SELECT COUNT(*) FROM jobs WHERE {condition}", values).fetchone()[0]
        rows = conn.execute(f"SELECT * FROM jobs WHERE {condition} ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                            (*values, limit, offset))
        return [_job(row) for row in rows], total

    def unfinished_jobs(self) -> list[JobRecord]:
        rows = self._conn().execute(f"SELECT * FROM jobs WHERE status IN {UNFINISHED} ORDER BY created_at")
        return [_job(row) for row in rows]


def _write_progress(conn: sqlite3.Connection, progress: JobProgress) -> None:
    """A job's counts; progress past its last start clears its stalled starts."""
    conn.execute(
        "UPDATE jobs SET processed = ?, added = ?, existing = ?, failed = ?, errors = ?,"
        " stalled_starts = CASE WHEN ? > processed THEN 0 ELSE stalled_starts END WHERE id = ?",
        (progress.processed, progress.added, progress.existing, progress.failed, json.dumps(progress.errors),
         progress.processed, progress.job_id))


_PLACE_COLUMNS = "id, map_id, content_hash, northing, easting, height, yaw, timestamp, tags, created_at, job_id"
_CHECKED_COLUMNS = "id, content_hash, descriptor, descriptor_checksum"
CHECK_CHUNK = 10_000  # rows verified at a time by damaged_places


class Descriptors(NamedTuple):
    ids: np.ndarray  # int64 [n]: the intact rows
    vectors: np.ndarray  # float32 [n, D]
    damaged: dict[int, str]  # place id -> what is wrong with its row


def check_rows(rows: list[tuple[int, str, bytes, int]], dim: int) -> Descriptors:
    """Split (id, content hash, descriptor, checksum) rows into the intact descriptors and the damaged rows: a blob
    that is not D float32 values, fails its checksum (descriptor_checksum) or holds a NaN or infinite value. A damaged
    row cannot be repaired from the record (its descriptor is the record): the place's file must be uploaded again."""
    size = 4 * dim
    ids, blobs, damaged = [], [], {}
    for place_id, content_hash, blob, checksum in rows:
        if not isinstance(blob, bytes) or len(blob) != size:
            damaged[place_id] = f"the descriptor has {len(blob) if isinstance(blob, bytes) else 0} bytes, not {size}"
        elif descriptor_checksum(content_hash, blob) != checksum:
            damaged[place_id] = "the descriptor fails its checksum"
        else:
            ids.append(place_id)
            blobs.append(blob)
    vectors = np.frombuffer(b"".join(blobs), dtype="<f4").reshape(len(ids), dim).astype(np.float32)
    finite = np.isfinite(vectors).all(axis=1)
    if not finite.all():
        for place_id in np.asarray(ids)[~finite].tolist():
            damaged[place_id] = "the descriptor holds NaN or infinite values"
        ids, vectors = [i for i, ok in zip(ids, finite) if ok], vectors[finite]
    return Descriptors(np.asarray(ids, dtype=np.int64), vectors, dict(sorted(damaged.items())))


def damaged_places(conn: sqlite3.Connection, map_id: int, dim: int) -> dict[int, str]:
    """The damaged rows of a map (check_rows), read CHECK_CHUNK rows at a time so a large map is never held whole."""
    cursor = conn.execute(f"SELECT {_CHECKED_COLUMNS} FROM places WHERE map_id = ? ORDER BY id", (map_id,))
    damaged: dict[int, str] = {}
    while rows := cursor.fetchmany(CHECK_CHUNK):
        damaged.update(check_rows(rows, dim).damaged)
    return damaged


def _place(row: sqlite3.Row) -> PlaceRecord:
    return PlaceRecord(
        id=row["id"],
        map_id=row["map_id"],
        content_hash=row["content_hash"],
        pose=Pose(row["northing"], row["easting"], row["height"], row["yaw"], row["timestamp"]),
        tags=json.loads(row["tags"]),
        created_at=row["created_at"],
        job_id=row["job_id"],
    )


def _map(row: sqlite3.Row) -> MapRecord:
    values = dict(row)
    values["profile"] = json.loads(values["profile"])
    return MapRecord(**values)


def _job(row: sqlite3.Row) -> JobRecord:
    values = dict(row)
    values["errors"] = json.loads(values["errors"])
    return JobRecord(**values)
