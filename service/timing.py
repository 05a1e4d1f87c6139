"""Where a request's time goes, sent back in a `Server-Timing` header (W3C Server Timing; browsers' developer tools
and `vxp bench service --http` read it).

The Metrics middleware (service/main.py) opens a record per HTTP request (`request`); code on the request's path
adds to it with `stage(name)` (the handler runs in a worker thread, which sees the record through the copied
context). The header then holds, in
milliseconds of wall time: `parse` (from the request's arrival to the handler's start: receiving the body, multipart
parsing, validation), each stage the handler ran (`read`: the upload's bytes; `decode`: file to encoder input;
`encode`; `search`: the index and the places' records), `serialise` (from the handler's return to the response's
start: response validation and JSON) and `total`.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

_RECORD: ContextVar[dict[str, float] | None] = ContextVar("vxp_server_timing", default=None)
HANDLER_START, HANDLER_END = "_handler_start", "_handler_end"


@contextmanager
def stage(name: str) -> Iterator[None]:
    """Add the wall time of the block to stage `name` of the current request (nothing outside a request)."""
    record = _RECORD.get()
    start = time.perf_counter()
    try:
        yield
    finally:
        if record is not None:
            record[name] = record.get(name, 0.0) + time.perf_counter() - start


@contextmanager
def handler() -> Iterator[None]:
    """Mark a route handler's body: what precedes it is `parse`, what follows it up to the response `serialise`."""
    record = _RECORD.get()
    if record is not None:
        record[HANDLER_START] = time.perf_counter()
    try:
        yield
    finally:
        if record is not None:
            record[HANDLER_END] = time.perf_counter()


def header_value(record: dict[str, float], arrived: float, now: float) -> str:
    """The Server-Timing value of a finished record: parse and serialise when the handler was marked, every stage,
    and total (milliseconds)."""
    parts = []
    if HANDLER_START in record:
        parts.append(("parse", record[HANDLER_START] - arrived))
    parts += [(name, seconds) for name, seconds in record.items() if not name.startswith("_")]
    if HANDLER_END in record:
        parts.append(("serialise", now - record[HANDLER_END]))
    parts.append(("total", now - arrived))
    return ", ".join(f"{name};dur={1e3 * seconds:.3f}" for name, seconds in parts)


def parse_header(value: str) -> dict[str, float]:
    """A Server-Timing value as name -> milliseconds (entries without a duration are skipped)."""
    out = {}
    for entry in value.split(","):
        name, *params = (p.strip() for p in entry.split(";"))
        for param in params:
            key, _, number = param.partition("=")
            if key == "dur" and name:
                out[name] = float(number)
    return out


@contextmanager
def request() -> Iterator[dict[str, float]]:
    """Open the timing record of one HTTP request (the Metrics middleware does, around the whole app)."""
    record: dict[str, float] = {}
    token = _RECORD.set(record)
    try:
        yield record
    finally:
        _RECORD.reset(token)
