"""Bulk upload: a tar or zip archive of files plus a manifest CSV, added to a map as a background job.

The archive is written durably under `store/uploads/`, its listing and manifest validated before the job is
acknowledged (service/archives.py: limits against archive bombs, member names, links; the places.csv format). One
worker thread runs jobs in order. A row whose file cannot be read or used (larger than VXP_MAX_BODY_BYTES, damaged,
undecodable, the wrong modality) fails alone: the job's errors give its line, file and cause. The whole job fails,
with the cause, only when the archive no longer passes those checks as it starts (damaged on disk since, or a
restart brought lower limits or other artifacts). A job interrupted by a kill is run again at the next start; places
already recorded are recognised by their content hash, so nothing is added twice.

A georeferenced job (kind GEOREFERENCED) takes point-cloud tiles and `trajectory.csv` instead (service/georef.py):
its tiles are loaded once, then each trajectory row is a place cut from them, with the same progress, per-line
errors and resumption (a cut's bytes are deterministic, so its content hash recognises it after a restart).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import BinaryIO

import numpy as np

from common.fsio import copy_atomic, fsync_folder
from service import georef, metrics
from service.archives import Row, inspect_archive, read_members
from service.errors import BadInput, NotFound, ServiceError
from service.retrieval import Retrieval, Sensing
from service.store import JobRecord, MapRecord

PLACES, GEOREFERENCED = "places", "georeferenced"  # the job kinds
MAX_REPORTED_ERRORS = 100
PROGRESS_EVERY = 10  # rows between progress writes to the record

log = logging.getLogger("vxp.service")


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
        if job.status not in ("queued", "running"):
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
        point_cloud_range = self.retrieval.encoders.manifest.cloud_encoder.point_cloud_range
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
        errors = [*job.errors, {"line": 0, "file": "", "error": message}]
        self.store.update_job(job_id, status=status, errors=errors, finished_at=time.time())
        Path(job.archive).unlink(missing_ok=True)  # a finished job is not run again
