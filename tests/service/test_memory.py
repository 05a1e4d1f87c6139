"""What bounds the server's memory under load: after the app is built its threads share one arena of glibc's malloc
per core (service/memory.py; checked in a fresh interpreter, through glibc's own malloc_info), and no more cloud
encodes run at once than the encoders have threads (service/encoders.py)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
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
print(json.dumps({"arenas": arenas, "cores": CORES}))
"""


def _probe(extra_env: dict[str, str] | None = None) -> dict[str, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.update({"PYTHONPATH": str(REPOSITORY), **(extra_env or {})})
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(PROBE)], check=False, env=env, capture_output=True,
                          text=True, timeout=120, cwd=REPOSITORY)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_the_app_s_threads_share_an_arena_per_core() -> None:
    probe = _probe()
    assert probe["arenas"] <= max(1, probe["cores"])  # glibc's default: up to 8 per core


def test_what_the_environment_tells_glibc_is_kept() -> None:
    from service.memory import limit_arenas

    # the process's own allocator is left alone here: the variable is given, so nothing is called
    assert limit_arenas({"MALLOC_ARENA_MAX": "4"}) is None
    probe = _probe({"MALLOC_ARENA_MAX": "1"})
    assert probe["arenas"] == 1


def test_no_more_cloud_encodes_run_at_once_than_the_encoders_have_threads(tmp_path) -> None:
    from service.encoders import Encoders
    from tests.service.conftest import build_artifacts, cloud_array

    encoders = Encoders(build_artifacts(tmp_path / "artifacts"), threads=2)
    lock, running, most = threading.Lock(), [0], [0]
    network = encoders._cloud

    def counted(tensor):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.2)  # long enough that the 8 callers overlap unless they are held back
        with lock:
            running[0] -= 1
        return network(tensor)

    encoders._cloud = counted
    points = cloud_array(0)
    with ThreadPoolExecutor(8) as pool:
        descriptors = list(pool.map(lambda _: encoders.encode_cloud(points)[0], range(8)))
    encoders.close()
    assert most[0] == 2
    assert all(np.array_equal(d, descriptors[0]) for d in descriptors)
