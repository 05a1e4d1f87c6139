"""The server's C heap (service/memory.py): after the app is built, large blocks freed go back to the system and the
threads share one arena per core. Each check runs in a fresh interpreter (glibc's malloc is set once per
process), read through glibc's own mallinfo2 and malloc_info."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")

PROBE = """
import ctypes, json, re, tempfile, threading

from common.host import CORES
from service.main import create_app
from service.settings import Settings

create_app(Settings(artifacts=None, store=None))  # builds the app only: no artifacts are loaded, no store opened
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.fdopen.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]


class Info(ctypes.Structure):  # struct mallinfo2
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                 "fsmblks", "uordblks", "fordblks", "keepcost")]


libc.mallinfo2.restype = Info
# A freed 4 MiB block, then a 3 MiB one: glibc's default raises its mmap threshold past 4 MiB on the free, and the
# 3 MiB block comes from the heap, where its pages stay resident after it is freed.
libc.free(libc.malloc(4 << 20))
block = libc.malloc(3 << 20)
mmapped = libc.mallinfo2().hblkhd
libc.free(block)

# Threads that allocate at the same time, each its first allocations: how many arenas they took.
count = 4 * CORES + 4
barrier = threading.Barrier(count + 1)
def work():
    libc.free(libc.malloc(1000))
    barrier.wait()
    barrier.wait()
threads = [threading.Thread(target=work) for _ in range(count)]
for thread in threads:
    thread.start()
barrier.wait()
with tempfile.TemporaryFile("w+") as out:
    stream = libc.fdopen(ctypes.c_int(__import__("os").dup(out.fileno())), b"w")
    libc.malloc_info(0, ctypes.c_void_p(stream))
    libc.fclose(ctypes.c_void_p(stream))
    out.seek(0)
    arenas = len(re.findall(r"<heap nr=", out.read()))
barrier.wait()
for thread in threads:
    thread.join()
print(json.dumps({"mmapped": mmapped, "arenas": arenas, "cores": CORES}))
"""


def _probe(extra_env: dict[str, str] | None = None) -> dict[str, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.update({"PYTHONPATH": str(REPOSITORY), **(extra_env or {})})
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(PROBE)], check=False, env=env, capture_output=True,
                          text=True, timeout=120, cwd=REPOSITORY)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_the_app_returns_large_freed_blocks_and_shares_an_arena_per_core() -> None:
    probe = _probe()
    assert probe["mmapped"] >= 3 << 20  # the 3 MiB block is an mmap of its own, given back on free
    assert probe["arenas"] <= max(1, probe["cores"])  # glibc's default: up to 8 per core


def test_what_the_environment_tells_glibc_is_kept() -> None:
    from service.memory import tune_malloc

    # the process's own allocator is left alone here: the variables are given, so nothing is called
    assert tune_malloc({"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_ARENA_MAX": "4"}) == {}
    probe = _probe({"MALLOC_ARENA_MAX": "1"})
    assert probe["arenas"] == 1
