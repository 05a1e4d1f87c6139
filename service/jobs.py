"""Bulk upload: a tar or zip archive of files plus a manifest CSV, added to a map as a background job.

The archive is written durably under `store/uploads/`, its listing and manifest validated before the job is
acknowledged (limits on members and unpacked size against archive bombs; member names that would escape the archive,
links, devices and encrypted members rejected). One worker thread runs jobs in order. A row whose file cannot be read
or used (larger than VXP_MAX_BODY_BYTES, damaged, undecodable, the wrong modality) fails alone: the job's errors give
its line, file and cause. The whole job fails, with the cause, only when the archive no longer passes those checks
as it starts (damaged on disk since, or a restart brought lower limits or other artifacts). A job interrupted by a
kill is run again at the next start; places already recorded are recognised by their content hash, so nothing is
added twice.

Manifest `places.csv` at the archive's root, one row per place:
    file,northing,easting[,height][,yaw][,timestamp][,tags]
`file` is the member's path inside the archive; `tags` a JSON object of strings.

A georeferenced job (kind GEOREFERENCED) takes point-cloud tiles and `trajectory.csv` instead (service/georef.py):
its tiles are loaded once, then each trajectory row is a place cut from them, with the same progress, per-line
errors and resumption (a cut's bytes are deterministic, so its content hash recognises it after a restart).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import lzma
import posixpath
import stat
import tarfile
import threading
import time
import uuid
import zipfile
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import IO, BinaryIO, TypeVar

import numpy as np

from service import georef, metrics
from service.errors import BadInput, NotFound, ServiceError, TooLarge, UnsupportedFormat
from service.retrieval import Retrieval, Sensing, check_pose
from service.store import JobRecord, MapRecord, Pose
from common.fsio import copy_atomic, fsync_folder

PLACES, GEOREFERENCED = "places", "georeferenced"  # the job kinds
MANIFEST_NAME = "places.csv"
REQUIRED_COLUMNS = ("file", "northing", "easting")
OPTIONAL_COLUMNS = ("height", "yaw", "timestamp", "tags")
MAX_MANIFEST_BYTES = 64 << 20
MAX_REPORTED_ERRORS = 100
PROGRESS_EVERY = 10  # rows between progress writes to the record
# What zipfile, tarfile and their decompressors raise on a damaged archive,
ARCHIVE_ERRORS = (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, zlib.error, lzma.LZMAError)
# and on a member: NotImplementedError for a zip compression method zipfile lacks.
MEMBER_ERRORS = (*ARCHIVE_ERRORS, NotImplementedError)

log = logging.getLogger("vxp.service")
T = TypeVar("T")


@dataclass(frozen=True)
class Row:
    line: int
    file: str
    pose: Pose
    tags: dict[str, str]


@dataclass(frozen=True)
class Member:
    name: str
    size: int


def safe_name(name: str) -> str:
    """The normalised member path; names that are absolute or climb out of the archive are refused."""
    if "\\" in name or name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise BadInput(f"archive member {name!r} has an absolute or Windows path; paths must be relative")
    normal = posixpath.normpath(name)
    if normal == ".." or normal.startswith("../"):
        raise BadInput(f"archive member {name!r} escapes the archive (path traversal)")
    return normal


def _archive_kind(path: Path) -> str:
    with open(path, "rb") as handle:
        head = handle.read(4)
    if head in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if tarfile.is_tarfile(path):
        return "tar"
    raise UnsupportedFormat("the bulk upload is not a zip or tar archive (tar may be gzip, bzip2 or xz compressed)")


def _files(path: Path) -> Iterator[tuple[str, int, Callable[[], IO[bytes] | None]]]:
    """(name, declared size, opener) of the archive's regular files in archive order; directories are skipped,
    links, devices and encrypted members refused. Listing and reading both go through here: both see the same."""
    try:
        if _archive_kind(path) == "zip":
            with zipfile.ZipFile(path) as archive:
                for info in archive.infolist():
                    if info.is_dir():
                        continue
                    if stat.S_ISLNK(info.external_attr >> 16):  # a Unix symlink: its data is the target's path
                        raise _not_regular(info.filename)
                    if info.flag_bits & 0x1:  # zipfile would need a password
                        raise BadInput(f"archive member {info.filename!r} is encrypted; encryption is not supported")
                    yield safe_name(info.filename), info.file_size, partial(archive.open, info)
        else:
            with tarfile.open(path, "r:*") as archive:
                for info in archive:
                    if info.isdir():
                        continue
                    if not info.isfile():
                        raise _not_regular(info.name)
                    yield safe_name(info.name), info.size, partial(archive.extractfile, info)
    except ARCHIVE_ERRORS as err:
        raise BadInput(f"the archive is corrupt: {err}") from None


def _not_regular(name: str) -> BadInput:
    return BadInput(f"archive member {name!r} is a link or device; only regular files are allowed")


def list_members(path: Path, max_members: int, max_unpacked: int) -> list[Member]:
    """The archive's regular files, checked against the limits while reading (a bomb is stopped early)."""
    members: list[Member] = []
    total = 0
    for name, size, _ in _files(path):
        total += size
        if len(members) >= max_members:
            raise TooLarge(f"the archive has more than {max_members} members (VXP_MAX_ARCHIVE_MEMBERS)")
        if total > max_unpacked:
            raise TooLarge(f"the archive unpacks to more than {max_unpacked} bytes (VXP_MAX_UNPACKED_BYTES)")
        members.append(Member(name, size))
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise BadInput(f"archive member {duplicate!r} appears twice")
    return members


def read_members(path: Path, wanted: set[str], max_bytes: int, limit: str) -> Iterator[tuple[str, Callable[[], bytes]]]:
    """(name, read) of the wanted members in archive order (one sequential pass, cheap for compressed tar).
    read() returns the member's bytes or raises an error naming it, so one bad member need not end the pass."""
    for name, _, opener in _files(path):
        if name in wanted:
            yield name, partial(_read, opener, name, max_bytes, limit)


def _read(opener: Callable[[], IO[bytes] | None], name: str, max_bytes: int, limit: str) -> bytes:
    """Read at most max_bytes: the size in an archive header may lie."""
    try:
        handle = opener()
        assert handle is not None  # a regular file always has data
        with handle:
            data = handle.read(max_bytes + 1)
    except MEMBER_ERRORS as err:  # e.g. a bad CRC, also what a zip member inflating past its declared size gives
        raise BadInput(f"archive member {name!r} could not be read: {err}") from None
    if len(data) > max_bytes:
        raise TooLarge(f"archive member {name!r} is larger than {max_bytes} bytes ({limit})")
    return data


def parse_csv(text: str, name: str, required: Sequence[str], optional: Sequence[str],
              parse_row: Callable[[dict[str, str | None], str, int], T]) -> list[T]:
    """The rows of a CSV with a header (places.csv, trajectory.csv), each parsed by parse_row(raw, where, line);
    missing, unknown and repeated columns, extra fields and csv faults are refused, every problem naming its line."""
    reader = csv.DictReader(io.StringIO(text))
    rows: list[T] = []
    try:
        check_columns(reader.fieldnames or [], required, optional, name)
        for raw in reader:
            line = reader.line_num  # the line the row ends on
            where = f"{name} line {line}"
            if None in raw:  # DictReader keeps the fields past the header's columns under None
                raise BadInput(f"{where}: the row has more fields than the header has columns")
            rows.append(parse_row(raw, where, line))
    except csv.Error as err:  # e.g. a field over the csv module's size limit; line_num is the line before the record
        raise BadInput(f"{name} line {reader.line_num + 1}: {err}") from None
    if not rows:
        raise BadInput(f"{name} has no rows")
    return rows


def check_columns(columns: Sequence[str], required: Sequence[str], optional: Sequence[str], name: str) -> None:
    """Refuse missing, unknown and repeated CSV columns."""
    missing = [c for c in required if c not in columns]
    if missing:
        raise BadInput(f"{name} lacks the columns {missing}; it needs {list(required)}")
    known = tuple(required) + tuple(optional)
    unknown = [c for c in columns if c not in known]
    if unknown:
        raise BadInput(f"{name} has unknown columns {unknown}; it may have {list(known)}")
    twice = [c for c in known if list(columns).count(c) > 1]
    if twice:
        raise BadInput(f"{name} has the columns {twice} more than once")


def parse_manifest(text: str, members: set[str]) -> list[Row]:
    """Rows of places.csv; every problem names its line."""
    return parse_csv(text, MANIFEST_NAME, REQUIRED_COLUMNS, OPTIONAL_COLUMNS, partial(_row, members=members))


def _row(raw: dict[str, str | None], where: str, line: int, members: set[str]) -> Row:
    file = (raw.get("file") or "").strip()
    if not file:
        raise BadInput(f"{where}: file is empty")
    try:
        file = safe_name(file)
    except BadInput as err:
        raise BadInput(f"{where}: {err.message}") from None
    if file not in members:
        directory = any(m.startswith(file + "/") for m in members)
        raise BadInput(f"{where}: file {file!r} is {'a directory' if directory else 'not in the archive'}")
    return Row(line, file, parse_pose(raw, where, REQUIRED_COLUMNS), parse_tags(raw.get("tags"), where))


def parse_pose(raw: dict[str, str | None], where: str, required: Sequence[str]) -> Pose:
    """A CSV row's northing, easting, height, yaw and timestamp (those in `required` must be given), checked."""
    values: dict[str, float | None] = {}
    for name in ("northing", "easting", "height", "yaw", "timestamp"):
        text = (raw.get(name) or "").strip()
        if not text:
            if name in required:
                raise BadInput(f"{where}: {name} is empty")
            values[name] = None
            continue
        try:
            values[name] = float(text)
        except ValueError:
            raise BadInput(f"{where}: {name} {text!r} is not a number") from None
    try:
        return check_pose(Pose(**values))  # type: ignore[arg-type]
    except BadInput as err:  # NaN or infinite
        raise BadInput(f"{where}: {err.message}") from None


def parse_tags(text: str | None, where: str) -> dict[str, str]:
    """Tags are a JSON object of strings, e.g. {"run": "2019-01-10", "weather": "rain"}."""
    if text is None or not text.strip():
        return {}
    try:
        tags = json.loads(text)
    except json.JSONDecodeError as err:
        raise BadInput(f"{where}: tags are not JSON ({err.msg})") from None
    except RecursionError:
        raise BadInput(f"{where}: tags are nested too deeply") from None
    if not isinstance(tags, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in tags.items()):
        raise BadInput(f'{where}: tags must be a JSON object of strings, e.g. {{"run": "a"}}')
    return tags


def inspect_archive(path: Path, max_members: int, max_unpacked: int) -> list[Row]:
    """Validate the archive's listing and manifest; returns the rows to add."""
    members = list_members(path, max_members, max_unpacked)
    names = {m.name for m in members}
    if MANIFEST_NAME not in names:
        raise BadInput(f"the archive has no {MANIFEST_NAME} at its root")
    return parse_manifest(read_text_member(path, MANIFEST_NAME, MAX_MANIFEST_BYTES), names - {MANIFEST_NAME})


def read_text_member(path: Path, name: str, max_bytes: int) -> str:
    """A member the listing has (a manifest) as UTF-8 text; the pass over the archive ends there."""
    with closing(read_members(path, {name}, max_bytes, f"the limit for {name}")) as reading:
        _, read = next(reading)
        return utf8_text(read(), name)


def utf8_text(data: bytes, name: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise BadInput(f"{name} is not UTF-8 text") from None


class JobRunner:
    """Accepts bulk uploads and runs them one after another on a worker thread."""

    def __init__(self, retrieval: Retrieval) -> None:
        self.retrieval = retrieval
        self.store = retrieval.store
        self.settings = retrieval.settings
        self.folder = self.settings.store / "uploads"
        self.folder.mkdir(exist_ok=True)
        self._queue: list[str] = []
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="vxp-jobs", daemon=True)

    def start(self) -> None:
        """Queue the jobs a previous process left unfinished and start the worker."""
        unfinished = self.store.unfinished_jobs()
        known = {Path(job.archive).name for job in unfinished}
        for orphan in self.folder.iterdir():  # an upload killed before its job was recorded
            if orphan.name not in known:
                orphan.unlink()
        for job in unfinished:
            log.info("resuming bulk job %s (%d/%d rows were done)", job.id, job.processed, job.total)
            self._enqueue(job.id)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def submit(self, record: MapRecord, upload: BinaryIO, kind: str = PLACES) -> JobRecord:
        """Store the archive durably, validate it and record the job; the job runs in the background.
        `kind`: PLACES (files and places.csv) or GEOREFERENCED (tiles and trajectory.csv, for a cloud map)."""
        if kind == GEOREFERENCED and record.modality != "cloud":
            raise BadInput(f"map {record.name!r} holds image places; georeferenced tiles make cloud places")
        job_id = uuid.uuid4().hex
        path = self.folder / f"{job_id}.archive"
        copy_atomic(upload, path)
        try:
            limits = (self.settings.max_archive_members, self.settings.max_unpacked_bytes)
            if kind == GEOREFERENCED:
                total = len(georef.inspect_georef_archive(path, *limits).rows)
            else:
                total = len(inspect_archive(path, *limits))
            job = self.store.create_job(job_id, record.id, str(path), total, kind)
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        self._enqueue(job_id)
        return job

    def _enqueue(self, job_id: str) -> None:
        with self._wake:
            if job_id not in self._queue:
                self._queue.append(job_id)
            self._wake.notify_all()

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._wake:
                while not self._queue and not self._stop.is_set():
                    self._wake.wait()
                if self._stop.is_set():
                    return
                job_id = self._queue.pop(0)
            try:
                self._run(self.store.get_job(job_id))
            except NotFound:
                log.info("bulk job %s stopped: its map was deleted", job_id)
            except ServiceError as err:  # the archive, the limits or the model changed since the job was accepted
                log.warning("bulk job %s failed: %s", job_id, err.message)
                self._finish(job_id, "failed", err.message)
            except Exception:  # a bug must not kill the worker; the job is marked failed with the reason
                log.exception("bulk job %s failed", job_id)
                self._finish(job_id, "failed", "internal error while processing the archive")

    def _run(self, job: JobRecord) -> None:
        if job.status in ("done", "failed"):
            return
        record = self.store.get_map(self.store.map_name(job.map_id))
        # Checked again, as on submission: a restart may bring other artifacts or limits, the archive may be damaged.
        self.retrieval.check_model(record)
        path = Path(job.archive)
        steps = self._georeferenced_steps(record, path) if job.kind == GEOREFERENCED else self._file_steps(record, path)
        # A resumed job starts its counts afresh: rows recorded before the kill now count as existing.
        counts = {"processed": 0, "added": 0, "existing": 0, "failed": 0}
        errors: list[dict[str, object]] = []
        self.store.update_job(job.id, status="running", starts=job.starts + 1, errors=errors, **counts)
        for line, file, add in steps:
            if self._stop.is_set():
                self.store.update_job(job.id, errors=errors, **counts)
                return  # still 'running' in the record: the next start resumes it
            outcome = self._outcome(line, file, add, errors)
            counts[outcome] += 1
            counts["processed"] += 1
            metrics.JOB_PLACES.inc(outcome=outcome)
            if counts["processed"] % PROGRESS_EVERY == 0:
                self.store.update_job(job.id, errors=errors, **counts)
        self.store.update_job(job.id, status="done", errors=errors, finished_at=time.time(), **counts)
        path.unlink(missing_ok=True)
        fsync_folder(self.folder)

    def _file_steps(self, record: MapRecord, path: Path) -> Iterator[tuple[int, str, Callable[[], bool]]]:
        """(line, file, add) per places.csv row, in archive order; add() records the row's place (True if new)."""
        rows = inspect_archive(path, self.settings.max_archive_members, self.settings.max_unpacked_bytes)
        by_file: dict[str, list[Row]] = defaultdict(list)
        for row in rows:
            by_file[row.file].append(row)
        for name, read in read_members(path, set(by_file), self.settings.max_body_bytes, "VXP_MAX_BODY_BYTES"):
            try:
                data: bytes | ServiceError = read()
            except ServiceError as err:  # too large or damaged: its rows fail alone, like those of a bad file
                data = err
            for row in by_file[name]:
                yield row.line, row.file, partial(self._add_file, record, row, data)

    def _add_file(self, record: MapRecord, row: Row, data: bytes | ServiceError) -> bool:
        if isinstance(data, ServiceError):
            raise data
        return self.retrieval.add_place(record, data, row.pose, row.tags, name=row.file)[1]

    def _georeferenced_steps(self, record: MapRecord, path: Path) -> Iterator[tuple[int, str, Callable[[], bool]]]:
        """(line, trajectory.csv, add) per trajectory row: the tiles are loaded once (a tile that cannot be read
        fails the job), then each row's cut is encoded and recorded."""
        settings = self.settings
        tiles, rows = georef.load_georef_archive(
            path, settings.max_archive_members, settings.max_unpacked_bytes, settings.max_tile_bytes,
            "VXP_MAX_TILE_BYTES", settings.max_georeferenced_points, settings.max_georeferenced_points)
        point_cloud_range = self.retrieval.encoders.manifest.point_cloud_range
        lidar = record.profile.get("virtual_lidar")
        for row, cut in georef.cut_trajectory(tiles, rows, point_cloud_range, lidar=lidar):
            yield row.line, georef.TRAJECTORY_NAME, partial(self._add_cut, record, row, cut)

    def _add_cut(self, record: MapRecord, row: georef.TrajectoryRow, cut: np.ndarray | BadInput) -> bool:
        if isinstance(cut, BadInput):
            raise cut
        # The cut is in the encoder's LiDAR frame already: the map's profile is not applied to it again.
        where = f"{georef.TRAJECTORY_NAME} line {row.line}"
        return self.retrieval.add_place(record, georef.scan_bytes(cut), row.pose, row.tags, name=where,
                                        sensing=Sensing())[1]

    def _outcome(self, line: int, file: str, add: Callable[[], bool], errors: list[dict[str, object]]) -> str:
        """Run one row's add: 'added', 'existing', or 'failed' with its error recorded (a deleted map ends the job)."""
        try:
            return "added" if add() else "existing"
        except NotFound:
            raise
        except ServiceError as err:
            if len(errors) < MAX_REPORTED_ERRORS:
                errors.append({"line": line, "file": file, "error": err.message})
            return "failed"

    def _finish(self, job_id: str, status: str, message: str) -> None:
        try:
            job = self.store.get_job(job_id)
        except NotFound:
            return
        errors = job.errors + [{"line": 0, "file": "", "error": message}]
        self.store.update_job(job_id, status=status, errors=errors, finished_at=time.time())
        Path(job.archive).unlink(missing_ok=True)  # a finished job is not run again
