"""How `vxp serve` runs uvicorn: an HTTP parser with a bound on a request's headers, and the log configuration that
prints the service's own lines (the `vxp` loggers) next to uvicorn's.
"""

from __future__ import annotations

import copy
from typing import Any

from uvicorn.config import LOGGING_CONFIG
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
LOG_DATE_FORMAT = "%Y-%m-%dT%H:%M:%S%z"  # ISO 8601, local time with its offset
HEADERS_TOO_LARGE = b"request headers too large (VXP_MAX_HEADER_BYTES)"


class BoundedHttpTools(HttpToolsProtocol):
    """uvicorn's httptools protocol, which has no bound of its own on the request line and headers (llhttp keeps
    them until they end: 64 MiB were taken whole): one request's header section may be up to the bound uvicorn
    gives h11 (`h11_max_incomplete_event_size`, set from VXP_MAX_HEADER_BYTES); beyond, 431 and the connection
    closes. The bytes are counted as they arrive, so what is held stays within the bound and one read."""

    def __init__(self, config: Any, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.header_limit: int = config.h11_max_incomplete_event_size
        self.header_bytes: int | None = 0  # of the header section being received; None while a body is

    def data_received(self, data: bytes) -> None:
        if self.header_bytes is not None:
            self.header_bytes += len(data)
        super().data_received(data)
        if self.header_bytes is not None and self.header_bytes > self.header_limit and not self.transport.is_closing():
            if self.cycle is None or self.cycle.response_complete:  # not in the middle of a previous answer
                self.transport.write(b"".join([
                    STATUS_LINE[431], b"content-type: text/plain; charset=utf-8\r\n",
                    b"content-length: %d\r\n" % len(HEADERS_TOO_LARGE), b"connection: close\r\n\r\n",
                    HEADERS_TOO_LARGE]))
            self.transport.close()

    def on_headers_complete(self) -> None:
        self.header_bytes = None
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self.header_bytes = 0  # the next request's headers may follow on this connection


def http_protocol(choice: str) -> type[HttpToolsProtocol] | str:
    """uvicorn's `http` for `vxp serve --http`: h11 (its own bound is the same setting), else the bounded httptools
    (auto: httptools installs with the service)."""
    return "h11" if choice == "h11" else BoundedHttpTools


def log_config(level: str) -> dict[str, Any]:
    """uvicorn's log configuration (its error and access logs as they are) plus the `vxp` loggers at `level`: one
    line each on stderr with the time, the level and the logger's name."""
    config = copy.deepcopy(LOGGING_CONFIG)
    config["formatters"]["vxp"] = {"format": LOG_FORMAT, "datefmt": LOG_DATE_FORMAT}
    config["handlers"]["vxp"] = {"class": "logging.StreamHandler", "formatter": "vxp", "stream": "ext://sys.stderr"}
    config["loggers"]["vxp"] = {"handlers": ["vxp"], "level": level.upper(), "propagate": False}
    return config
