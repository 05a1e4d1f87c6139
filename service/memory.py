"""The C heap of the server process (glibc's malloc), tuned so that its RSS under a steady load stays flat.

Two glibc defaults made the RSS of a server under 50 clients climb for as long as the load lasted
(benchmarks/service-soak.md):
- malloc serves a block from an mmap of its own only above a threshold that it raises to the size of every such
  block freed (up to 32 MiB). After the first few requests, the request bodies, decoded arrays and encoder tensors
  (hundreds of kB to a few MB each) all came from the arenas, where the freed space of one request stays resident
  and fragmented by the small objects between them. A fixed threshold keeps them in mmaps, which go back to the
  system when they are freed (and a fixed threshold also keeps the arenas' trim threshold fixed, so their free tops
  go back too).
- Each new thread gets an arena of its own, up to 8 per core: the request threads (40 in the thread pool), the
  event loop's and the libraries' threads each kept their own high-water mark. One arena per core is as many as can
  be busy at once.

A value that the environment gives glibc itself (MALLOC_MMAP_THRESHOLD_, MALLOC_ARENA_MAX) is kept. Elsewhere than
glibc nothing is changed.
"""

from __future__ import annotations

import ctypes
import os

from common.host import CORES

# mallopt parameters, from glibc's malloc.h
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8

MMAP_THRESHOLD_BYTES = 128 << 10  # glibc's own starting threshold, kept fixed
ENVIRONMENT = {M_MMAP_THRESHOLD: "MALLOC_MMAP_THRESHOLD_", M_ARENA_MAX: "MALLOC_ARENA_MAX"}


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - only glibc has it
        return libc
    except (OSError, AttributeError):
        return None


def tune_malloc(environ: dict[str, str] | None = None) -> dict[str, int]:
    """Fix malloc's mmap threshold and limit its arenas to one per core (for the threads started from now on);
    the parameters set, by their environment variable's name (none where the C library is not glibc)."""
    environ = os.environ if environ is None else environ
    libc = _glibc()
    if libc is None:
        return {}
    done = {}
    for parameter, value in ((M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES), (M_ARENA_MAX, max(1, CORES))):
        name = ENVIRONMENT[parameter]
        if not environ.get(name) and libc.mallopt(parameter, value) == 1:  # mallopt returns 1 on success
            done[name] = value
    return done
