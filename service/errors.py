"""Errors the service turns into JSON responses: each carries its HTTP status and a message naming the problem."""

from __future__ import annotations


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


class ConfigError(Exception):
    """Bad settings or artifacts at start-up: the service cannot start; the message says what to fix."""
