"""`vxp bench service --http`: a load test of the retrieval service over HTTP, from this process against a server in
another (its own on loopback per path, or a running one at --url).

For each query kind (image: real KITTI photos as JPEG at --image-size; cloud: the real KITTI scans as .bin;
descriptor: random descriptors as JSON), first --lone requests one at a time (the latency of a lone request, beside
the bare encode of the same input by the same encoders in this process), then --clients concurrent clients, each
with its own connection, sending back to back for --seconds. Per request: the status, the latency and the server's
own breakdown from its Server-Timing header (service/timing.py). A path is a set of service settings: `new` the
defaults, `old` the settings that restore the request path before issue 23 (PATHS), or
`LABEL:VXP_X=V,VXP_Y=W` (a sweep of a setting); the paths run one after the other on the same map and inputs so
that their figures compare.
"""

from __future__ import annotations

import asyncio
import io
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from common.report import table
from model.errors import VxpError
from service.encoders import Encoders
from service.formats import Limits, decode
from service.retrieval import Sensing, encoder_cloud, image_fit
from service.settings import Settings
from service.timing import parse_header

KITTI = Path(__file__).resolve().parents[2] / "tests" / "data" / "kitti_object"  # three real frames and scans
# A path's entries are the server's environment (an empty value removes the variable) and, the keys that start
# with --, its `python -m service` options. old: the request path before issue 23 (whole JPEG decode, no
# micro-batching, 4 threads, spinning ONNX threads, OpenMP's own wait policy, uvicorn's h11 parser and asyncio loop).
PATHS = {"new": {}, "old": {"VXP_JPEG_DRAFT": "false", "VXP_IMAGE_BATCH": "1", "VXP_SEARCH_BATCH": "1",
                            "VXP_THREADS": "4", "VXP_ONNX_SPINNING": "true", "OMP_WAIT_POLICY": "", "--http": "h11",
                            "--loop": "asyncio"}}
# What a path may set: service settings, uvicorn options and the environment the libraries under it read (glibc's
# malloc, OpenMP, Python's own: PYTHONPATH runs another checkout's service).
SETTING_PREFIXES = ("VXP_", "--", "MALLOC_", "OMP_", "PYTHON")
KINDS = ("image", "cloud", "descriptor")
TOKEN = "bench-admin-token"


@dataclass
class Outcome:
    """The requests of one kind on one path: latencies (s) of the successful ones, errors, server stages (ms)."""

    latencies: list[float] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)
    stages: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0
    server_cpu: float | None = None  # CPU seconds the server process used meanwhile (None: not ours to read)
    client_cpu: float = 0.0  # CPU seconds of this process (the load generator)

    def cpu_ms(self, seconds: float | None) -> str:
        """CPU ms per request (a table cell)."""
        count = len(self.latencies) + sum(self.errors.values())
        return f"{1e3 * seconds / count:.1f}" if seconds is not None and count else "-"

    def add(self, status: int | str, latency: float, timing: str | None) -> None:
        if status == 200:
            self.latencies.append(latency)
            if timing:
                self.stages.append(parse_header(timing))
        else:
            self.errors[str(status)] = self.errors.get(str(status), 0) + 1

    def percentile_ms(self, q: float) -> float:
        return 1e3 * float(np.percentile(self.latencies, q)) if self.latencies else float("nan")

    def stage_ms(self) -> dict[str, float]:
        names = dict.fromkeys(name for s in self.stages for name in s)
        return {name: float(np.mean([s.get(name, 0.0) for s in self.stages])) for name in names}


def path_settings(spec: str) -> tuple[str, dict[str, str]]:
    """A --paths entry: `new`, `old` or `LABEL:VXP_X=V,--option=W` -> (label, settings and server options)."""
    if spec in PATHS:
        return spec, PATHS[spec]
    label, _, assignments = spec.partition(":")
    pairs = [a.partition("=") for a in assignments.split(",")]
    if not label or not assignments or any(not key.startswith(SETTING_PREFIXES) or not eq for key, eq, _ in pairs):
        raise VxpError(f"--paths {spec!r}: expected new, old or LABEL:VXP_SETTING=VALUE[,--SERVE_OPTION=VALUE...]"
                       " (MALLOC_*, OMP_* and PYTHON* variables too)")
    return label, {key: value for key, _, value in pairs}


def image_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise VxpError(f"--image-size {text!r}: expected WIDTHxHEIGHT, e.g. 1600x900") from None
    if width <= 0 or height <= 0:
        raise VxpError(f"--image-size {text!r}: both sides must be positive")
    return width, height


def query_files(size: tuple[int, int]) -> dict[str, list[bytes]]:
    """The queries of each file kind: the KITTI frames (and their mirror images) as JPEG (quality 90) at `size`,
    the KITTI scans as KITTI .bin."""
    frames = [Image.open(p).convert("RGB") for p in sorted((KITTI / "image_2").glob("*.png"))]
    images = []
    for frame in frames + [f.transpose(Image.Transpose.FLIP_LEFT_RIGHT) for f in frames]:
        out = io.BytesIO()
        frame.resize(size, Image.Resampling.BICUBIC).save(out, "JPEG", quality=90)
        images.append(out.getvalue())
    scans = [p.read_bytes() for p in sorted((KITTI / "velodyne").glob("*.bin"))]
    return {"image": images, "cloud": scans}


def map_places(count: int, seed: int = 0) -> Iterator[tuple[bytes, float, float]]:
    """Places for the cloud map: the KITTI scans turned about z and thinned at random, at random positions."""
    rng = np.random.default_rng(seed)
    scans = [np.fromfile(p, dtype="<f4").reshape(-1, 4) for p in sorted((KITTI / "velodyne").glob("*.bin"))]
    for i in range(count):
        points = scans[i % len(scans)]
        angle = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(angle), np.sin(angle)
        kept = points[rng.random(len(points)) < 0.9].copy()
        kept[:, :2] = kept[:, :2] @ np.array([[c, s], [-s, c]], dtype=np.float32)
        yield kept.astype("<f4").tobytes(), float(rng.uniform(0, 2000)), float(rng.uniform(0, 2000))


def bare_ms(artifacts: Path, files: dict[str, list[bytes]], settings: Settings, repeats: int = 5
            ) -> dict[str, tuple[float, float]]:
    """Per file kind, median ms of the service's decode of the upload (JPEG draft decode as the path's settings
    say) and of the encoder call alone (on the decoded input fitted as the service fits it), with the encoders the
    path's server loads (its image encoder and thread count) loaded here: the floor that the server's own work
    adds to. Each is timed in a
    loop of its own, so the floor is a lower bound (a KITTI scan's decode after an encode took 1.4 against 0.6 ms
    in a loop, ad hoc)."""
    encoders = Encoders(artifacts, settings.threads, image_encoder=settings.image_encoder)
    m = encoders.manifest
    limits = Limits(max_points=2_000_000, max_image_pixels=50_000_000)
    out = {}
    for kind, blobs in files.items():
        decodes, encodes = [], []
        fit = image_fit(m, {})
        image_size = fit.decode_size if kind == "image" and settings.jpeg_draft else None
        for data in blobs:
            for _ in range(repeats):
                start = time.perf_counter()
                decoded = decode(data, limits, "bench", "xyzi" if kind == "cloud" else "auto", image_size)
                decodes.append(time.perf_counter() - start)
            if kind == "image":
                rgb = fit.fit(decoded)
                encodes += [encoders.encode_image(rgb)[1] for _ in range(repeats)]
            else:
                points = encoder_cloud(decoded, m, Sensing(), "bench")
                encodes += [encoders.encode_cloud(points)[1] for _ in range(repeats)]
        out[kind] = (1e3 * float(np.median(decodes)), 1e3 * float(np.median(encodes)))
    encoders.close()
    return out


def free_port() -> int:
    """A loopback port free now, for a server started next."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextmanager
def local_server(artifacts: Path, env: dict[str, str], port: int) -> Iterator[tuple[str, int]]:
    """A service process on loopback over a fresh store with the path's settings; its URL and process id."""
    import httpx

    options = [part for key, value in env.items() if key.startswith("--") for part in (key, value)]
    environment = {key: value for key, value in {**os.environ, "VXP_ADMIN_TOKEN": TOKEN, **env}.items()
                   if value and not key.startswith("--")}
    with tempfile.TemporaryDirectory(prefix="vxp-load-") as store:
        server = subprocess.Popen(
            [sys.executable, "-m", "service", "--artifacts", str(artifacts), "--store", store, "--port", str(port),
             "--log-level", "warning", *options], env=environment)
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 120
            while True:
                if server.poll() is not None:
                    raise VxpError(f"the benchmark server exited during start-up (status {server.returncode})")
                if time.monotonic() > deadline:
                    raise VxpError("the benchmark server did not become ready within 120 s")
                try:
                    if httpx.get(f"{url}/v1/ready", timeout=5).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            yield url, server.pid
        finally:
            server.terminate()
            server.wait(timeout=60)


def fill_map(url: str, name: str, places: int) -> None:
    import httpx

    headers = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=url, timeout=120) as client:
        client.post("/v1/maps", json={"name": name, "modality": "cloud"}, headers=headers).raise_for_status()
        for data, northing, easting in map_places(places):
            client.post(f"/v1/maps/{name}/places", files={"file": ("scan.bin", data)},
                        data={"northing": northing, "easting": easting, "point_layout": "xyzi"},
                        headers=headers).raise_for_status()


Prepared = tuple[str, dict[str, str], bytes]  # path, headers, body


def prepared_requests(kind: str, files: dict[str, list[bytes]], dim: int, map_name: str, descriptors: int = 64
                      ) -> list[Prepared]:
    """The requests of a kind, encoded once (multipart or JSON bodies), so that the load generator spends its CPU
    on sending them rather than on building them again."""
    import httpx

    requests = []
    if kind == "descriptor":
        rng = np.random.default_rng(0)
        for _ in range(descriptors):
            body = {"descriptor": rng.standard_normal(dim).astype(np.float32).tolist(), "k": 5}
            requests.append(httpx.Request("POST", f"http://bench/v1/maps/{map_name}/query/descriptor", json=body))
    else:
        name = "photo.jpg" if kind == "image" else "scan.bin"
        data = {"k": "5"} if kind == "image" else {"k": "5", "point_layout": "xyzi"}
        for blob in files[kind]:
            requests.append(httpx.Request("POST", f"http://bench/v1/maps/{map_name}/query",
                                          files={"file": (name, blob)}, data=data))
    return [(r.url.path, {"content-type": r.headers["content-type"]}, r.read()) for r in requests]


def process_cpu_seconds(pid: int | None) -> float | None:
    """User + system CPU seconds of a process so far (Linux /proc; None elsewhere or without a pid)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except (OSError, TypeError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime: fields 14 and 15


async def _drive(url: str, requests: list[Prepared], clients: int, seconds: float | None, count: int | None,
                 pid: int | None) -> Outcome:
    """`clients` clients, each its own connection, sending back to back for `seconds` (or `count` requests in all,
    one client: the lone latency). pid: the server's process, whose CPU time is read before and after."""
    import httpx

    outcome = Outcome()
    server_cpu, client_cpu = process_cpu_seconds(pid), time.process_time()
    start = time.perf_counter()
    deadline = start + seconds if seconds is not None else None
    issued = 0

    def more() -> bool:
        return issued < (count or 0) if deadline is None else time.perf_counter() < deadline

    async def client_loop() -> None:
        nonlocal issued
        async with httpx.AsyncClient(base_url=url, timeout=60) as client:
            while more():
                path, headers, body = requests[issued % len(requests)]
                issued += 1
                sent = time.perf_counter()
                try:
                    response = await client.post(path, content=body, headers=headers)
                    outcome.add(response.status_code, time.perf_counter() - sent, response.headers.get("server-timing"))
                except httpx.HTTPError as err:
                    outcome.add(type(err).__name__, time.perf_counter() - sent, None)

    await asyncio.gather(*(client_loop() for _ in range(clients)))
    outcome.seconds = time.perf_counter() - start
    end_cpu = process_cpu_seconds(pid)
    outcome.server_cpu = None if server_cpu is None or end_cpu is None else end_cpu - server_cpu
    outcome.client_cpu = time.process_time() - client_cpu
    return outcome


def measure(url: str, kinds: list[str], files: dict[str, list[bytes]], dim: int, map_name: str, clients: int,
            seconds: float, lone: int, pid: int | None = None) -> dict[str, tuple[Outcome, Outcome]]:
    """Per kind: (lone requests, the concurrent load), after two warm-up requests."""
    out = {}
    for kind in kinds:
        requests = prepared_requests(kind, files, dim, map_name)
        asyncio.run(_drive(url, requests, 1, None, 2, pid))  # warm-up: first-request costs left out
        alone = asyncio.run(_drive(url, requests, 1, None, lone, pid))
        loaded = asyncio.run(_drive(url, requests, clients, seconds, None, pid))
        out[kind] = (alone, loaded)
    return out


STAGES = ("parse", "read", "decode", "encode", "search", "serialise")


def _stages_cell(outcome: Outcome) -> str:
    ms = outcome.stage_ms()
    return " / ".join(f"{ms[s]:.1f}" if s in ms else "-" for s in STAGES)


def report(results: dict[str, dict[str, tuple[Outcome, Outcome]]], bare: dict[str, dict[str, tuple[float, float]]],
           header: list[str], clients: int, seconds: float) -> str:
    """The markdown report: lone latency against the bare encode (per path: its thread count), then the load, per
    path and kind."""
    lines = ["# Retrieval service under load (HTTP)", "", *header, "",
             "## Lone requests (one at a time)", "",
             "Latency end to end over loopback; the bare decode and the bare encode are the service's decode of the"
             " upload (with the path's JPEG setting) and the encoder call alone on the decoded, fitted input, each"
             " in the benchmark's process with the path's thread count: their sum is a lower bound of a request"
             " (each is timed in a loop of its own). Server:"
             " mean ms of " + " / ".join(STAGES) + " from its Server-Timing header; server CPU: ms of CPU time per"
             " request of the server process, all its threads (idle threads that spin count here).", ""]
    lone = []
    for path, kinds in results.items():
        for kind, (alone, _) in kinds.items():
            p50 = alone.percentile_ms(50)
            if kind in bare.get(path, {}):
                decode, encode = bare[path][kind]
                cells = [f"{decode:.1f}", f"{encode:.1f}", f"{p50 / encode:.1f}x", f"{p50 / (decode + encode):.1f}x"]
            else:
                cells = ["-"] * 4
            lone.append([path, kind, len(alone.latencies), f"{p50:.1f}", f"{alone.percentile_ms(95):.1f}", *cells,
                         _stages_cell(alone), alone.cpu_ms(alone.server_cpu)])
    lines += table(["path", "kind", "requests", "p50 ms", "p95 ms", "bare decode ms", "bare encode ms",
                    "p50 / bare encode", "p50 / (decode + encode)", "server ms", "server CPU ms"], lone,
                   align="llrrrrrrrlr")
    lines += ["", f"## {clients} concurrent clients for {seconds:g} s", "",
              ("Each client its own connection, requests back to back; throughput counts the successful ones. CPU: ms"
               " of CPU time per request (user + system) of the server process and of the load generator (this"
               " process), whose sum over 2 cores bounds the throughput."), ""]
    load = []
    for path, kinds in results.items():
        for kind, (_, loaded) in kinds.items():
            errors = ", ".join(f"{n} x {status}" for status, n in loaded.errors.items()) or "0"
            rate = len(loaded.latencies) / loaded.seconds if loaded.seconds else float("nan")
            load.append([path, kind, len(loaded.latencies) + sum(loaded.errors.values()), errors, f"{rate:.1f}",
                         *(f"{loaded.percentile_ms(q):.0f}" for q in (50, 95, 99)), _stages_cell(loaded),
                         loaded.cpu_ms(loaded.server_cpu), loaded.cpu_ms(loaded.client_cpu)])
    lines += table(["path", "kind", "requests", "errors", "requests/s", "p50 ms", "p95 ms", "p99 ms", "server ms",
                    "server CPU ms", "generator CPU ms"], load, align="llrlrrrrlrr")
    if "new" in results and "old" in results:
        lines += ["", "New path against old, throughput under load:", ""]
        for kind in results["new"]:
            if kind in results["old"]:
                new, old = results["new"][kind][1], results["old"][kind][1]
                ratio = (len(new.latencies) / new.seconds) / max(len(old.latencies) / old.seconds, 1e-9)
                lines.append(f"- {kind}: {ratio:.2f}x")
    return "\n".join(lines) + "\n"
