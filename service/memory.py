"""The C heap of the server process (glibc's malloc): the request threads share one arena per core.

glibc gives each new thread an arena of its own, up to 8 per core, and an arena keeps the high-water mark of what
its threads held at once (what they free stays resident, fragmented by the small objects between the blocks). Under
50 clients the request threads (40 in the thread pool), the event loop's and the libraries' threads each kept their
own: the server's RSS climbed for as long as the load lasted (benchmarks/service-soak.md). One arena per core is as
many as can be busy at once.

A value that the environment gives glibc itself (MALLOC_ARENA_MAX) is kept; elsewhere than glibc nothing is done.
"""

from __future__ import annotations

import ctypes
import os

from common.host import CORES

M_ARENA_MAX = -8  # mallopt's parameter, from glibc's malloc.h
ENVIRONMENT = "MALLOC_ARENA_MAX"


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - only glibc has it
        return libc
    except (OSError, AttributeError):
        return None


def limit_arenas(environ: dict[str, str] | None = None) -> int | None:
    """Limit glibc's malloc to one arena per core, for the threads started from now on; the limit set (None: the
    environment sets its own, or the C library is not glibc)."""
    environ = os.environ if environ is None else environ
    libc = _glibc()
    if libc is None or environ.get(ENVIRONMENT):
        return None
    count = max(1, CORES)
    return count if libc.mallopt(M_ARENA_MAX, count) == 1 else None  # mallopt returns 1 on success
