"""Bulk upload: a tar or zip archive of files plus a manifest CSV, added to a map as a background job.

The archive is written durably under `store/uploads/`, its listing and manifest validated before the job is
acknowledged (service/archives.py: limits against archive bombs, member names, links; the places.csv format). One
worker thread runs jobs in order. A row whose file cannot be read or used (larger than VXP_MAX_BODY_BYTES, damaged,
undecodable, the wrong modality) fails alone: the job's errors give its line, file and cause. The whole job fails,
with the cause, only when the archive no longer passes those checks as it starts (damaged on disk since, or a
restart brought lower limits or other artifacts), or when it stopped the service on every one of
VXP_JOB_MAX_STALLED_STARTS starts in a row before making any progress (killed or crashed on the same row).

Counts survive restarts: rows are done in archive order and a row that adds a place writes the job's counts in the
place's own transaction (service/store.py JobProgress), so `added` is the places recorded with the job's id and a
job interrupted by a kill goes on at the next start from its last recorded row; rows past it that were done
before the kill (only rows that added nothing) are done again, with the same outcome.

An admin can cancel a job: a queued one at once, a running one before its next row (the places it added stay). A
job whose map is deleted ends 'map deleted'. A storage error (a full disk: service/errors.py storage_fault) pauses
the job: it keeps its archive and its record and retries, with a growing delay, until writes succeed again.

A georeferenced job (kind GEOREFERENCED) takes point-cloud tiles and `trajectory.csv` instead (service/georef.py):
its tiles are loaded once per start, then each trajectory row is a place cut from them, with the same progress,
per-line errors and resumption (a cut's bytes are deterministic, so its content hash recognises it after a restart).
"""

from __future__ import annotations

import logging
import threading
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
from service.errors import BadInput, Conflict, InsufficientStorage, NotFound, ServiceError, storage_fault
from service.retrieval import Retrieval, Sensing
from service.store import UNFINISHED, JobProgress, JobRecord, MapRecord

PLACES, GEOREFERENCED = "places", "georeferenced"  # the job kinds
MAX_REPORTED_ERRORS = 100
PROGRESS_EVERY = 10  # rows that add nothing between progress writes to the record (a row that adds writes it)
PAUSE_FIRST_SECONDS, PAUSE_MAX_SECONDS = 0.5, 30.0  # retry delays of a job paused by a storage error

Step = tuple[int, str, Callable[[JobProgress], bool]]  # (line, file, add): add(progress) records the row's place

log = logging.getLogger("vxp.service")


class Cancelled(Exception):
    """The running job was cancelled; it stops before its next row."""


class JobRunner:
    """Accepts bulk uploads and runs them one after another on a worker thread."""

    def __init__(self, retrieval: Retrieval) -> None:
        self.retrieval = retrieval
        self.store = retrieval.store
        self.settings = retrieval.settings
        self.folder = self.settings.store / "uploads"
        self.folder.mkdir(exist_ok=True)
        self._queue: list[str] = []
        self._wake = threading.Condition()  # guards the queue, _current and _cancelled
        self._current: str | None = None  # the job the worker runs
        self._cancelled = False  # the current job was cancelled
        self._stop = threading.Event()
        self.paused: dict[str, str] = {}  # job id -> the storage error it waits on
        self._thread = threading.Thread(target=self._work, name="vxp-jobs", daemon=True)

    def start(self) -> None:
        """Queue the jobs a previous process left unfinished and start the worker."""
        unfinished = self.store.unfinished_jobs()
        known = {Path(job.archive).name for job in unfinished}
        for orphan in self.folder.iterdir():  # an upload killed before its job was recorded, or a finished job's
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

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a queued or running job (404 if unknown, 409 if it has ended): the record says 'cancelled' at once;
        a running job stops before its next row, keeping the places it added."""
        job = self.store.get_job(job_id)
        if not self.store.finish_job(job_id, "cancelled"):
            raise Conflict(f"job {job_id} has ended already ({self.store.get_job(job_id).status})")
        log.info("bulk job %s cancelled (%d/%d rows were done)", job_id, job.processed, job.total)
        with self._wake:
            if job_id in self._queue:
                self._queue.remove(job_id)
            if self._current == job_id:  # the worker deletes its archive when it stops
                self._cancelled = True
                self._wake.notify_all()
            else:
                Path(job.archive).unlink(missing_ok=True)
        return self.store.get_job(job_id)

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
                self._current, self._cancelled = job_id, False
            try:
                self._process(job_id)
            finally:
                with self._wake:
                    self._current = None
                self.paused.pop(job_id, None)

    def _process(self, job_id: str) -> None:
        """Start the job and run it to its end; a storage error pauses it, and it goes on from its record once writes
        succeed again (the retries are not starts)."""
        delay, job, started = PAUSE_FIRST_SECONDS, None, None
        while True:
            try:
                if started is None:
                    job = started = self.store.start_job(job_id)
                    if started is None:  # cancelled, or its map deleted, while queued
                        break
                    if job.stalled_starts > self.settings.job_max_stalled_starts:
                        self._fail(job_id, f"the service stopped on each of the job's last {job.stalled_starts - 1}"
                                   f" starts before row {job.processed + 1} of {job.total} was done (killed or"
                                   " crashed while processing it); the job was not started again")
                        break
                else:
                    job = self.store.get_job(job_id)
                    if job.status not in UNFINISHED:
                        break
                if self._run(job, started):
                    return  # stopped with the service: the next start resumes it
                break
            except Cancelled:
                break
            except NotFound:  # the map was deleted: delete_map ended the job 'map deleted'
                log.info("bulk job %s stopped: its map was deleted", job_id)
                break
            except ServiceError as err:  # the archive, the limits or the model changed since the job was accepted
                self._fail(job_id, err.message)
                break
            except Exception as err:
                if not storage_fault(err):  # a bug must not kill the worker; the job fails with the cause
                    log.exception("bulk job %s failed", job_id)
                    self._fail(job_id, f"internal error while processing the archive: {type(err).__name__}: {err}")
                    break
                message = InsufficientStorage.of(err, self.settings.store).message
                if job_id not in self.paused:
                    log.warning("bulk job %s paused: %s", job_id, message)
                self.paused[job_id] = message
                with self._wake:
                    self._wake.wait_for(lambda: self._stop.is_set() or self._cancelled, timeout=delay)
                if self._stop.is_set():
                    if started is not None:
                        self._stopped(started)
                    return
                delay = min(2 * delay, PAUSE_MAX_SECONDS)
        record = self.store.get_job(job_id)
        Path(record.archive).unlink(missing_ok=True)  # a finished job is not run again
        fsync_folder(self.folder)

    def _run(self, job: JobRecord, started: JobRecord) -> bool:
        """Do the job's rows from its last recorded one (`job`: its record now; `started`: as this start found it);
        True if the service is stopping (the job stays running)."""
        record = self.store.get_map(self.store.map_name(job.map_id))
        # Checked again, as on submission: a restart may bring other artifacts or limits, the archive may be damaged.
        self.retrieval.check_model(record)
        path = Path(job.archive)
        steps = (self._georeferenced_steps(record, path, job.processed) if job.kind == GEOREFERENCED
                 else self._file_steps(record, path, job.processed))
        progress = JobProgress(job.id, job.processed, job.added, job.existing, job.failed, list(job.errors))
        unrecorded = 0  # rows done since the last write of the progress
        for line, file, add in steps:
            if self._stop.is_set() or self._cancelled:
                if unrecorded:
                    self.store.record_progress(progress)
                if self._cancelled:
                    raise Cancelled
                self._stopped(started)
                return True
            progress, outcome = self._do(line, file, add, progress)
            metrics.JOB_PLACES.inc(outcome=outcome)
            unrecorded = 0 if outcome == "added" else unrecorded + 1
            if unrecorded >= PROGRESS_EVERY:
                self.store.record_progress(progress)
                unrecorded = 0
            if not unrecorded:  # a write succeeded: a paused job goes on
                self.paused.pop(job.id, None)
        if unrecorded:
            self.store.record_progress(progress)
        self.store.finish_job(job.id, "done")
        return False

    def _stopped(self, started: JobRecord) -> None:
        """The service stops while the job runs: a start that made no progress did not fail either, and is not
        counted as stalled (on a disk still full the write fails, and it is)."""
        try:
            if self.store.get_job(started.id).processed == started.processed:
                self.store.unstall_job(started.id, started.stalled_starts - 1)
        except Exception as err:
            if not storage_fault(err):
                raise
            log.warning("bulk job %s: its start could not be uncounted: %s", started.id, err)

    def _file_steps(self, record: MapRecord, path: Path, skip: int) -> Iterator[Step]:
        """(line, file, add) per places.csv row, in archive order, from row `skip` on (the rows before are done)."""
        rows = inspect_archive(path, self.settings.max_archive_members, self.settings.max_unpacked_bytes)
        by_file: dict[str, list[Row]] = defaultdict(list)
        for row in rows:
            by_file[row.file].append(row)
        position = 0
        for name, read in read_members(path, set(by_file), self.settings.max_body_bytes, "VXP_MAX_BODY_BYTES"):
            todo = by_file[name][max(skip - position, 0):]
            position += len(by_file[name])
            if not todo:  # every row of this file is done: not read again
                continue
            try:
                data: bytes | ServiceError = read()
            except ServiceError as err:  # too large or damaged: its rows fail alone, like those of a bad file
                data = err
            for row in todo:
                yield row.line, row.file, partial(self._add_file, record, row, data)

    def _add_file(self, record: MapRecord, row: Row, data: bytes | ServiceError, progress: JobProgress) -> bool:
        if isinstance(data, ServiceError):
            raise data
        return self.retrieval.add_place(record, data, row.pose, row.tags, name=row.file, job=progress)[1]

    def _georeferenced_steps(self, record: MapRecord, path: Path, skip: int) -> Iterator[Step]:
        """(line, trajectory.csv, add) per trajectory row from row `skip` on: the tiles are loaded once (a tile that
        cannot be read fails the job), then each row's cut is encoded and recorded."""
        settings = self.settings
        tiles, rows = georef.load_georef_archive(
            path, settings.max_archive_members, settings.max_unpacked_bytes, settings.max_tile_bytes,
            "VXP_MAX_TILE_BYTES", settings.max_georeferenced_points, settings.max_georeferenced_points)
        point_cloud_range = self.retrieval.encoders.manifest.cloud_encoder.point_cloud_range
        lidar = record.profile.get("virtual_lidar")
        for row, cut in georef.cut_trajectory(tiles, rows[skip:], point_cloud_range, lidar=lidar):
            yield row.line, georef.TRAJECTORY_NAME, partial(self._add_cut, record, row, cut)

    def _add_cut(self, record: MapRecord, row: georef.TrajectoryRow, cut: np.ndarray | BadInput,
                 progress: JobProgress) -> bool:
        if isinstance(cut, BadInput):
            raise cut
        # The cut is in the encoder's LiDAR frame already: the map's profile is not applied to it again.
        where = f"{georef.TRAJECTORY_NAME} line {row.line}"
        return self.retrieval.add_place(record, georef.scan_bytes(cut), row.pose, row.tags, name=where,
                                        sensing=Sensing(), job=progress)[1]

    def _do(self, line: int, file: str, add: Callable[[JobProgress], bool],
            progress: JobProgress) -> tuple[JobProgress, str]:
        """Do one row: the progress after it and its outcome, 'added' (the place and the progress were written
        together), 'existing', or 'failed' with its error kept (a deleted map or a storage error ends the run)."""
        try:
            if add(progress.after("added")):
                return progress.after("added"), "added"
            return progress.after("existing"), "existing"
        except NotFound:
            raise
        except ServiceError as err:
            if len(progress.errors) < MAX_REPORTED_ERRORS:
                progress.errors.append({"line": line, "file": file, "error": err.message})
            return progress.after("failed"), "failed"

    def _fail(self, job_id: str, message: str) -> None:
        if self.store.finish_job(job_id, "failed", message):
            log.warning("bulk job %s failed: %s", job_id, message)
