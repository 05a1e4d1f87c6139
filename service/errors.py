"""Errors the service turns into JSON responses: each carries its HTTP status and a message naming the problem."""

from __future__ import annotations

import errno
import os
import sqlite3
from pathlib import Path

# What a write meets on a full, over-quota, read-only or failing disk: storage, not a bug and not the client's fault.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO})
SQLITE_STORAGE_MESSAGES = ("database or disk is full", "disk i/o error", "attempt to write a readonly database")


class ServiceError(Exception):
    """A request the service refuses; never a bug. `status` is the HTTP status of the response, `headers` any
    headers it carries (Retry-After of a 503)."""

    status = 400

    def __init__(self, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.headers = headers or {}


class BadInput(ServiceError):
    """Well-formed request, content that cannot be used (truncated file, NaN coordinates, wrong length)."""

    status = 422


class UnsupportedFormat(ServiceError):
    status = 415


class TooLarge(ServiceError):
    status = 413


class Unauthorized(ServiceError):
    status = 401


class Forbidden(ServiceError):
    status = 403


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class NotReady(ServiceError):
    status = 503


class Busy(ServiceError):
    """The service is at its capacity (service/admission.py): retry after the seconds its Retry-After header says."""

    status = 503

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message, {"Retry-After": str(retry_after)})


class InsufficientStorage(ServiceError):
    """A write failed for want of storage (507); the message names the folder and what to do."""

    status = 507

    @classmethod
    def of(cls, err: BaseException, folder: Path, what: str = "the store") -> InsufficientStorage:
        reason = os.strerror(err.errno) if isinstance(err, OSError) and err.errno else str(err)
        return cls(f"cannot write to {what} {folder}: {reason}; free space on its disk (or make it writable again),"
                   " then retry (the service goes on by itself: nothing acknowledged was lost)")


def storage_fault(err: BaseException | None) -> bool:
    """Whether `err` is a storage error: an OSError of STORAGE_ERRNOS, or SQLite's 'database or disk is full' and
    kin (sqlite3.OperationalError is no OSError)."""
    if isinstance(err, OSError):
        return err.errno in STORAGE_ERRNOS
    if isinstance(err, sqlite3.OperationalError):
        return any(message in str(err).lower() for message in SQLITE_STORAGE_MESSAGES)
    return False


class ConfigError(Exception):
    """Bad settings or artifacts at start-up: the service cannot start; the message says what to fix."""
