"""Uploaded files decoded in worker processes, where a deadline and a memory cap can really stop a decode.

A decode that hangs or eats memory (a hostile header, a parser's bug) cannot be stopped inside the server: a thread
cannot be killed, and the memory it took stays with the process. So every upload is decoded by one of
`decode_workers` processes (`DecodePool`): a worker past `decode_seconds` is killed (SIGKILL) and replaced, and the
request gets 422 naming the file and the setting; each worker's address space is capped at its own size at start
plus `decode_memory_bytes` (RLIMIT_AS), and a decode that runs into the cap (MemoryError, or the worker dying) is
413. The memory of a stopped decode goes with its process. An image is decoded and fitted to the image encoder's
input inside the worker (`decode_upload`), so only that small array comes back.

Workers come from a forkserver that has imported this module (numpy, PIL, the parsers), never from a fork of the
threaded server: starting one is a fork of a small, single-threaded process. `decode_workers` 0 decodes in the
calling thread, without deadline or cap (tests, embedding).

`decode_cost` estimates a decode's memory from the file's header before anything is decoded, for the budget of
concurrent decodes (service/admission.py).
"""

from __future__ import annotations

import io
import multiprocessing
import os
import pickle
import queue
import resource
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection
from typing import Any, TypeVar

import numpy as np
from PIL import Image

from common.manifest import Camera
from service.errors import BadInput, ServiceError, TooLarge
from service.formats import Decoded, Limits, decode
from service.las import check_header
from service.profiles import decode_size, fit_image

T = TypeVar("T")

# Peak memory of a decode per unit of its input, measured with the pool (benchmarks/service-faults.md: a worker's
# peak RSS minus its RSS at rest): an image about this many bytes per pixel decoded (PNG 7000 x 7000 RGB, fitted: PIL's
# 4-byte bitmap, the RGB array, the resize's copy); a binary point file (npy, .bin, binary PLY and PCD, LAS) about
# this many bytes per byte of the file (the bytes sent to the worker, the parsed table, the float64 cloud), an ASCII
# one (PLY, PCD: a string per number) more.
IMAGE_BYTES_PER_PIXEL = 14
CLOUD_BYTES_PER_BYTE = 8
ASCII_BYTES_PER_BYTE = 24
LAZ_BYTES_PER_POINT = 96  # a compressed LAS: its points are counted in the header, not in its bytes


@dataclass(frozen=True)
class ImageFit:
    """How an image becomes the image encoder's input (profiles.fit_image): the sensor profile, the training
    camera, the encoder's input size, and whether a JPEG may be decoded at a reduced DCT scale (jpeg_draft)."""

    width: int
    height: int
    camera: Camera
    profile: dict[str, Any] = field(default_factory=dict)
    draft: bool = True

    def decode_size(self, width: int, height: int) -> tuple[int, int]:
        return decode_size(width, height, self.profile, self.camera, self.width, self.height)

    def fit(self, decoded: Decoded) -> np.ndarray:
        return fit_image(decoded.array, self.profile, self.camera, self.width, self.height, decoded.source_size,
                         decoded.scale)


def decode_upload(data: bytes, limits: Limits, name: str, layout: str, fit: ImageFit) -> Decoded:
    """formats.decode, with an image's array already the encoder's input (fit); a cloud as decoded."""
    decoded = decode(data, limits, name, layout, fit.decode_size if fit.draft else None)
    if decoded.modality == "image":
        return replace(decoded, array=fit.fit(decoded))
    return decoded


def decode_cost(data: bytes, fit: ImageFit) -> int:
    """The estimated peak memory of decoding `data` (decode_upload), from its header: the pixels decoded for an
    image (a JPEG at its draft scale), the point count of a compressed LAS, else the file's length."""
    if data.startswith((b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n")):
        try:
            with Image.open(io.BytesIO(data)) as image:  # reads the header only
                width, height = image.size
            reduction = _draft_reduction(width, height, fit) if data[0] == 0xFF and fit.draft else 1
        except (OSError, SyntaxError, ValueError, ServiceError):  # the decode says why, cheaply
            return len(data)
        return max(len(data), width * height * IMAGE_BYTES_PER_PIXEL // reduction**2)
    if data.startswith(b"LASF"):
        try:
            header = check_header(data)
        except ValueError:  # the decode says why, cheaply
            return len(data)
        if header.compressed:
            return max(len(data) * CLOUD_BYTES_PER_BYTE, header.point_count * LAZ_BYTES_PER_POINT)
    head = data[:4096]
    if head.startswith((b"ply", b"# .PCD", b"VERSION")) and b"ascii" in head.lower():
        return len(data) * ASCII_BYTES_PER_BYTE
    return len(data) * CLOUD_BYTES_PER_BYTE


def _draft_reduction(width: int, height: int, fit: ImageFit) -> int:
    """The factor libjpeg's draft mode divides each side by (1, 2, 4 or 8) for the size fit needs."""
    need_width, need_height = fit.decode_size(width, height)
    return next(k for k in (8, 4, 2, 1) if k == 1 or (width / k >= need_width and height / k >= need_height))


# --- the pool ---------------------------------------------------------------------------------------------------


class _Worker:
    def __init__(self, context: Any, memory_bytes: int) -> None:
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_serve, args=(child, memory_bytes), name="vxp-decode", daemon=True)
        self.process.start()
        child.close()

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.conn.close()


class DecodePool:
    """`workers` decode processes; `run` gives one a function and its arguments, and stops it past `seconds`.
    The caller limits how many run at once (service/admission.py); `run` takes an idle worker or starts one."""

    def __init__(self, workers: int, seconds: float, memory_bytes: int) -> None:
        self.workers, self.seconds, self.memory_bytes = workers, seconds, memory_bytes
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload([__name__])
        self._idle: queue.SimpleQueue[_Worker] = queue.SimpleQueue()
        self._all: set[_Worker] = set()
        for _ in range(workers):
            self._idle.put(self._start())

    def _start(self) -> _Worker:
        worker = _Worker(self._context, self.memory_bytes)
        self._all.add(worker)
        return worker

    def _take(self) -> _Worker:
        try:
            return self._idle.get_nowait()
        except queue.Empty:
            return self._start()

    def close(self) -> None:
        for worker in list(self._all):
            worker.kill()
        self._all.clear()

    def run(self, function: Callable[..., T], *args: Any, name: str) -> T:
        """function(*args) in a worker (in this thread when the pool has no workers); `name` is the file the
        messages name. A ServiceError raised there is raised here."""
        if not self.workers:
            return function(*args)
        worker = self._take()
        reusable = False
        try:
            worker.conn.send((function, args))
            if not worker.conn.poll(self.seconds):
                raise BadInput(f"decoding {name} took longer than {self.seconds:g} s (VXP_DECODE_SECONDS); it was"
                               " stopped")
            try:
                outcome, value = _receive(worker.conn)
            except (EOFError, OSError):  # the worker died: the cap's doing, or a parser's crash on the file
                worker.kill()
                raise TooLarge(f"decoding {name} stopped its worker ({_death(worker.process.exitcode)}): it needs"
                               f" more than {self.memory_bytes} bytes (VXP_DECODE_MEMORY_BYTES) or the file is"
                               " malformed") from None
            if outcome == "memory":
                raise TooLarge(f"decoding {name} needs more than {self.memory_bytes} bytes (VXP_DECODE_MEMORY_BYTES)")
            reusable = True
            if outcome == "refused":
                raise value
            if outcome == "failed":
                raise RuntimeError(f"decoding {name} failed in its worker:\n{value}")
            return value
        finally:
            if reusable:
                self._idle.put(worker)
            else:  # stopped, out of memory or dead: its process goes, with what it held; a fresh one takes its place
                worker.kill()
                self._all.discard(worker)
                self._idle.put(self._start())


def _send(conn: Connection, value: object) -> None:
    """Send `value` with its arrays' bytes out of band (pickle protocol 5): a decoded cloud's array goes through the
    pipe as it lies in memory, where a plain send would copy it into a pickle first (and the receiver out of one)."""
    buffers: list[pickle.PickleBuffer] = []
    head = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    raws = [buffer.raw() for buffer in buffers]
    conn.send((head, [raw.nbytes for raw in raws]))
    for raw in raws:
        conn.send_bytes(raw)


def _receive(conn: Connection) -> Any:
    """What _send sent; each array in a writable buffer of its own."""
    head, sizes = conn.recv()
    buffers = []
    for size in sizes:
        buffer = bytearray(size)
        conn.recv_bytes_into(buffer)
        buffers.append(buffer)
    return pickle.loads(head, buffers=buffers)


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        return f"signal {signal.Signals(-exitcode).name}"
    return f"exit status {exitcode}"


def _serve(conn: Connection, memory_bytes: int) -> None:
    """A worker: cap the address space, then run the tasks the connection brings until it closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C in a terminal is the server's to handle
    hard = resource.getrlimit(resource.RLIMIT_AS)[1]
    limit = _address_space() + memory_bytes
    resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    while True:
        try:
            function, args = conn.recv()
        except EOFError:
            return
        try:
            reply: tuple[str, object] = ("done", function(*args))
        except ServiceError as err:
            reply = ("refused", err)
        except MemoryError:
            reply = ("memory", None)
        except Exception:  # noqa: BLE001 - a bug: sent back, the server logs it as an internal error
            reply = ("failed", traceback.format_exc())
        try:
            _send(conn, reply)
        except MemoryError:
            _send(conn, ("memory", None))


def _address_space() -> int:
    """This process's virtual memory size in bytes (VmSize)."""
    with open(f"/proc/{os.getpid()}/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0
