"""`vxp bench faults`: what hostile and costly inputs cost the retrieval service, written to
benchmarks/service-faults.md.

Each scenario (--scenarios; all by default) starts its own `python -m service` process on loopback over the artifacts
and a fresh temporary store (vxp/bench/load.py local_server), but `integrity`, which uses service.store directly.
Memory is the server process's own (VmRSS, and VmHWM, its peak, reset before the measured step), plus, where decodes
run in worker processes, the server and its workers together, sampled every 20 ms.

- headers: one GET with a 64 MiB header over a raw socket: the answer, RSS, time to the answer.
- las: the LAS whose header announces 0xFFFFFFFF VLRs (issue 34, item 1) sent --requests times to /v1/encode, a
  query and a place upload.
- deadline: a legal but slow upload (an ASCII PLY of PLY_POINTS points) under a short VXP_DECODE_SECONDS, and with
  the default deadline.
- png8: 8 concurrent 7000 x 7000 PNGs to /v1/encode, the default decode workers vs VXP_DECODE_WORKERS=0.
- overhead: the median /v1/encode of a 1242 x 375 PNG and of a 120,000-point .bin, default workers vs 0, both servers
  up and measured in interleaved rounds.
- bomb: a tar.gz of a 2 GiB member of zeros (some 2 MB) submitted to places/bulk.
- integrity: the checksums' cost at --places places of the artifacts' descriptor width.

A full disk and kill rounds are tests (tests/service/test_disk_full.py, tests/service/test_kill_rounds.py), not
scenarios here. Running some scenarios writes a report of those alone (the notes are kept either way).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import socket
import sqlite3
import statistics
import tarfile
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import faiss
import numpy as np
from PIL import Image

from common.report import command, relative, table, write_report
from service.encoders import load_manifest
from service.index import MapIndex, index_ids
from service.settings import Settings
from service.store import Store, descriptor_checksum
from vxp.bench import machine
from vxp.bench.load import TOKEN, free_port, local_server
from vxp.bench.soak import tree_rss_mib

MIB = 1 << 20
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
HEADER_BYTES = 64 * MIB
PNG_SIDE, PNG_CLIENTS = 7000, 8
PLY_POINTS = 800_000  # an ASCII PLY of some 30 MB: seconds to parse, inside every limit
SHORT_DEADLINE_S = 2.0
BOMB_BYTES = 2048 * MIB
UPLOAD_PATHS = (("/v1/encode", {}, False), ("/v1/maps/m/query", {}, False),
                ("/v1/maps/m/places", {"northing": "1", "easting": "2"}, True))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--artifacts", type=Path, default=Path("demo/artifacts"), help="artifact folder served")
    parser.add_argument("--scenarios", nargs="+", choices=list(SCENARIOS), default=list(SCENARIOS),
                        help="the scenarios to run (default: all)")
    parser.add_argument("--requests", type=int, default=20, help="hostile LAS uploads per path")
    parser.add_argument("--encodes", type=int, default=200, help="/v1/encode requests per input and server (overhead)")
    parser.add_argument("--places", type=int, default=100_000, help="places of the map whose checks are timed")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/service-faults.md"), help="report")


# --- inputs -------------------------------------------------------------------------------------------------------


def vlr_bomb(points: int = 100) -> bytes:
    """The file of issue 34, item 1: a laspy-written LAS 1.2 of `points` points whose header announces 0xFFFFFFFF
    VLRs (some 3 KB)."""
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales, las.header.offsets = [0.001] * 3, [0.0] * 3
    xyz = np.random.default_rng(0).uniform([1, -20, -3], [40, 20, 10], size=(points, 3))
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    buffer = io.BytesIO()
    las.write(buffer)
    data = bytearray(buffer.getvalue())
    data[100:104] = (0xFFFFFFFF).to_bytes(4, "little")  # number_of_vlrs, at byte 100 of every LAS header
    return bytes(data)


def ascii_ply(points: int) -> bytes:
    """A legal ASCII PLY of `points` points inside the cloud encoder's usual range: slow to parse."""
    rng = np.random.default_rng(0)
    rows = np.hstack([rng.uniform([1, -20, -3], [40, 20, 10], (points, 3)), rng.uniform(0, 1, (points, 1))])
    header = (f"ply\nformat ascii 1.0\nelement vertex {points}\nproperty float x\nproperty float y\n"
              "property float z\nproperty float intensity\nend_header\n")
    return header.encode() + "".join(f"{x:.6f} {y:.6f} {z:.6f} {i:.6f}\n" for x, y, z, i in rows.tolist()).encode()


def png(pixels: np.ndarray | Image.Image) -> bytes:
    image = pixels if isinstance(pixels, Image.Image) else Image.fromarray(pixels)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def gzip_bomb(path: Path, size: int = BOMB_BYTES) -> Path:
    """A tar.gz of a valid places.csv and one member of `size` zero bytes, streamed (never held whole); gzip's
    default level packs the zeros some 1000 to 1."""

    class Zeros:
        left = size

        def read(self, n: int) -> bytes:
            n = min(n, self.left)
            self.left -= n
            return bytes(n)

    with tarfile.open(path, "w:gz") as archive:
        manifest = b"file,northing,easting\nzeros.npy,0,0\n"
        info = tarfile.TarInfo("places.csv")
        info.size = len(manifest)
        archive.addfile(info, io.BytesIO(manifest))
        info = tarfile.TarInfo("zeros.npy")
        info.size = size
        archive.addfile(info, Zeros())  # type: ignore[arg-type]
    return path


# --- measuring ----------------------------------------------------------------------------------------------------


def exchange(url: str, request: bytes, timeout: float = 30.0) -> bytes:
    """Send raw bytes (as far as the server takes them) and return what it answers before it closes or pauses."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as sock:
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            sock.sendall(request)  # a server that stops reading closes: its answer, if any, is read below
        answer = b""
        with contextlib.suppress(ConnectionResetError):
            while b"\r\n\r\n" not in answer and (data := sock.recv(65536)):
                answer += data
        return answer


def memory(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (peak RSS) of a process, in bytes."""
    values = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            values[key] = int(rest.split()[0]) * 1024
    return values


def reset_peak(pid: int) -> None:
    """Start a process's VmHWM again from its RSS now (Linux: 5 to clear_refs), so the next peak is the step's."""
    Path(f"/proc/{pid}/clear_refs").write_text("5")


def tree_rss(pid: int) -> int:
    """RSS of a process and its descendants (the decode workers), in bytes (vxp.bench.soak.tree_rss_mib)."""
    return round(tree_rss_mib(pid) * MIB)


@contextlib.contextmanager
def sampled_peak(pid: int, every_s: float = 0.02) -> Iterator[list[int]]:
    """The largest tree_rss seen while the block runs: [peak] once it exits."""
    peak, stop = [tree_rss(pid)], threading.Event()

    def sample() -> None:
        while not stop.wait(every_s):
            peak[0] = max(peak[0], tree_rss(pid))

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield peak
    finally:
        stop.set()
        thread.join()


def answers(statuses: list[int]) -> str:
    """`200 x 3, 503 x 5`."""
    return ", ".join(f"{status} x {n}" for status, n in sorted(Counter(statuses).items()))


def encode(client, data: bytes, name: str):
    return client.post("/v1/encode", files={"file": (name, data)})


def error_text(response) -> str:
    try:
        return str(response.json().get("error", response.text))
    except ValueError:
        return response.text


def client_for(url: str, timeout: float = 120):
    import httpx

    return httpx.Client(base_url=url, timeout=timeout)


@contextlib.contextmanager
def server(artifacts: Path, **env: str) -> Iterator[tuple[str, int]]:
    """A service process over a fresh store, its settings VXP_<NAME> from `env`; its URL and process id."""
    with local_server(artifacts, {f"VXP_{k.upper()}": v for k, v in env.items()}, free_port()) as served:
        yield served


# --- scenarios ----------------------------------------------------------------------------------------------------


def headers(args: argparse.Namespace) -> dict[str, object]:
    with server(args.artifacts) as (url, pid):
        before = memory(pid)["VmRSS"]
        reset_peak(pid)
        start = time.perf_counter()
        answer = exchange(url, b"GET /v1/health HTTP/1.1\r\nHost: x\r\nX-Filler: " + b"a" * HEADER_BYTES + b"\r\n\r\n")
        seconds = time.perf_counter() - start
        peak = memory(pid)["VmHWM"]
        line = answer.split(b"\r\n", 1)[0].decode("latin-1")
        return {"header_bytes": HEADER_BYTES, "answer": line or "closed without an answer", "seconds": seconds,
                "rss_before": before, "rss_peak": peak, "rss_after": memory(pid)["VmRSS"],
                "limit": Settings.max_header_bytes}


def las(args: argparse.Namespace) -> dict[str, object]:
    data = vlr_bomb()
    with server(args.artifacts) as (url, pid), client_for(url, 60) as client:
        client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=ADMIN).raise_for_status()
        encode(client, data, "bomb.las")  # warm-up: laspy's import
        before, rows, message = memory(pid)["VmRSS"], [], ""
        for path, form, admin in UPLOAD_PATHS:
            statuses, times = [], []
            for _ in range(args.requests):
                start = time.perf_counter()
                response = client.post(path, files={"file": ("bomb.las", data)}, data=form,
                                       headers=ADMIN if admin else {})
                times.append(time.perf_counter() - start)
                statuses.append(response.status_code)
                message = error_text(response)
            rows.append({"path": path, "admin": admin, "answers": answers(statuses),
                         "median_ms": 1e3 * statistics.median(times), "max_ms": 1e3 * max(times)})
        return {"bytes": len(data), "requests": args.requests, "paths": rows, "rss_before": before,
                "rss_after": memory(pid)["VmRSS"], "message": message}


def deadline(args: argparse.Namespace) -> dict[str, object]:
    data, rows = ascii_ply(PLY_POINTS), []
    for seconds in (SHORT_DEADLINE_S, Settings.decode_seconds):
        with server(args.artifacts, decode_seconds=str(seconds)) as (url, pid), client_for(url) as client:
            encode(client, png(np.zeros((48, 64, 3), np.uint8)), "warm.png").raise_for_status()
            before, tree_before = memory(pid)["VmRSS"], tree_rss(pid)
            with sampled_peak(pid) as peak:
                start = time.perf_counter()
                response = encode(client, data, "slow.ply")
                took = time.perf_counter() - start
            after = memory(pid)["VmRSS"]
            after_tree = tree_rss(pid)
            rows.append({"decode_seconds": seconds, "status": response.status_code, "seconds": took,
                         "message": error_text(response) if response.status_code != 200 else "",
                         "rss_before": before, "rss_after": after, "tree_before": tree_before, "tree_peak": peak[0],
                         "tree_after": after_tree,
                         "next": encode(client, png(np.zeros((48, 64, 3), np.uint8)), "next.png").status_code})
    return {"bytes": len(data), "points": PLY_POINTS, "rows": rows}


def png8(args: argparse.Namespace) -> dict[str, object]:
    data, rows = png(Image.new("L", (PNG_SIDE, PNG_SIDE))), []
    for workers in (str(Settings.decode_workers), "0"):
        with server(args.artifacts, decode_workers=workers) as (url, pid), client_for(url) as client:
            encode(client, png(np.zeros((48, 64, 3), np.uint8)), "warm.png").raise_for_status()
            baseline, tree_baseline = memory(pid)["VmRSS"], tree_rss(pid)
            reset_peak(pid)
            with sampled_peak(pid) as peak, ThreadPoolExecutor(PNG_CLIENTS) as threads:
                start = time.perf_counter()
                responses = list(threads.map(lambda _: encode(client, data, "big.png"), range(PNG_CLIENTS)))
                took = time.perf_counter() - start
            rows.append({"workers": int(workers), "answers": answers([r.status_code for r in responses]),
                         "retry_after": all("retry-after" in r.headers for r in responses if r.status_code == 503),
                         "seconds": took, "baseline": baseline, "peak": memory(pid)["VmHWM"],
                         "after": memory(pid)["VmRSS"], "tree_baseline": tree_baseline,
                         "tree_peak": peak[0]})
    return {"bytes": len(data), "budget": Settings.decode_budget_bytes, "rows": rows}


def overhead(args: argparse.Namespace) -> dict[str, object]:
    rng = np.random.default_rng(0)
    cloud = np.hstack([rng.uniform([1, -20, -3], [40, 20, 10], (120_000, 3)), rng.uniform(0, 1, (120_000, 1))])
    inputs = {"1242 x 375 PNG": (png(rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)), "frame.png"),
              "120,000-point .bin": (cloud.astype("<f4").tobytes(), "scan.bin")}
    settings = (str(Settings.decode_workers), "0")
    rounds = 10
    times: dict[tuple[str, str], list[float]] = {(i, w): [] for i in inputs for w in settings}
    with contextlib.ExitStack() as stack:
        clients = {w: stack.enter_context(client_for(stack.enter_context(server(args.artifacts, decode_workers=w))[0]))
                   for w in settings}
        for name, (data, filename) in inputs.items():
            for w in settings:
                encode(clients[w], data, filename).raise_for_status()  # warm-up
            for _ in range(rounds):  # interleaved, so both servers see the machine's same moments
                for w in settings:
                    for _ in range(max(1, args.encodes // rounds)):
                        start = time.perf_counter()
                        encode(clients[w], data, filename).raise_for_status()
                        times[name, w].append(time.perf_counter() - start)
    return {"settings": [int(w) for w in settings], "requests": len(next(iter(times.values()))),
            "rows": [{"input": name, "bytes": len(data),
                      "median_ms": {w: 1e3 * statistics.median(times[name, w]) for w in settings}}
                     for name, (data, _) in inputs.items()]}


def bomb(args: argparse.Namespace) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="vxp-bomb-") as folder:
        path = gzip_bomb(Path(folder) / "bomb.tar.gz")
        with server(args.artifacts) as (url, _), client_for(url) as client:
            client.post("/v1/maps", json={"name": "m", "modality": "cloud"}, headers=ADMIN).raise_for_status()
            start = time.perf_counter()
            with path.open("rb") as archive:
                response = client.post("/v1/maps/m/places/bulk", files={"archive": ("bomb.tar.gz", archive)},
                                       headers=ADMIN)
            return {"bytes": path.stat().st_size, "member": BOMB_BYTES, "status": response.status_code,
                    "seconds": time.perf_counter() - start, "message": error_text(response)}


def integrity(args: argparse.Namespace) -> dict[str, object]:
    """The checksums' cost: verified reads and loads against plain ones, best of 3 to 5 on the same data."""
    dim = load_manifest(args.artifacts).descriptor_dim
    with tempfile.TemporaryDirectory(prefix="vxp-integrity-") as tmp:
        store = Store(Path(tmp) / "store")
        record = store.create_map("m", "cloud", "exact", "h" * 64, dim)
        vectors = np.random.default_rng(0).normal(size=(args.places, dim)).astype("<f4")
        rows = []
        for i, vector in enumerate(vectors):
            blob, content_hash = vector.tobytes(), f"{i:064x}"
            rows.append((record.id, content_hash, 0.0, float(i), "{}", blob, descriptor_checksum(content_hash, blob),
                         0.0))
        plain = sqlite3.connect(store.path, isolation_level=None)  # a plain read, as descriptors() was before
        plain.execute("BEGIN IMMEDIATE")
        plain.executemany("INSERT INTO places (map_id, content_hash, northing, easting, tags, descriptor,"
                          " descriptor_checksum, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", rows)
        plain.execute("COMMIT")
        del rows

        def read_unverified() -> np.ndarray:
            blobs = [b for (b,) in plain.execute("SELECT descriptor FROM places WHERE map_id = ? ORDER BY id",
                                                 (record.id,))]
            return np.frombuffer(b"".join(blobs), "<f4").reshape(len(blobs), dim).astype(np.float32)

        folder = Path(tmp) / "indexes"
        folder.mkdir()
        index = MapIndex(store.get_map("m"), store, folder)
        index.load()
        index.save_if_changed(force=True)

        def load_unverified() -> bool:  # MapIndex.load before checksums: the file, its ids against the record's
            saved = faiss.deserialize_index(np.fromfile(index.path, dtype=np.uint8))
            return np.array_equal(np.sort(index_ids(saved)), store.place_ids(record.id))

        steps = [("descriptors_plain", read_unverified, 5),
                 ("descriptors_verified", lambda: store.descriptors(record.id, dim), 5),
                 ("damaged_places", lambda: store.damaged_places(record.id, dim), 5),
                 ("rebuild", index.rebuild, 3),
                 ("load_plain", load_unverified, 3),
                 ("sha256", lambda: hashlib.sha256(np.fromfile(index.path, np.uint8)).digest(), 3),
                 ("load_verified", lambda: MapIndex(store.get_map("m"), store, folder).load(), 3)]
        result: dict[str, object] = {name: best(step, n) for name, step, n in steps}
        result.update(places=args.places, dim=dim, index_bytes=index.path.stat().st_size)
        plain.close()
        store.close()
    return result


def best(step: Callable[[], object], repeats: int) -> float:
    """The shortest of `repeats` runs of `step`, in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return min(times)


SCENARIOS: dict[str, Callable[[argparse.Namespace], dict[str, object]]] = {
    "headers": headers, "las": las, "deadline": deadline, "png8": png8, "overhead": overhead, "bomb": bomb,
    "integrity": integrity,
}


# --- the report ---------------------------------------------------------------------------------------------------


def mib(n: object) -> str:
    return f"{int(n) / MIB:,.0f} MiB"  # type: ignore[call-overload]


def section(name: str, r: dict) -> list[str]:
    """A scenario's part of the report, from its figures."""
    if name == "headers":
        return ["## A 64 MiB request header", "",
                (f"One `GET /v1/health` with an `X-Filler` header of {r['header_bytes']:,} bytes over a raw socket,"
                 f" default settings (VXP_MAX_HEADER_BYTES {r['limit']:,}). Server RSS before, its peak (VmHWM) and"
                 " after."), "",
                *table(["answer", "RSS before", "peak", "after", "time to the answer"],
                       [[r["answer"], mib(r["rss_before"]), mib(r["rss_peak"]), mib(r["rss_after"]),
                         f"{r['seconds']:.2f} s"]], align="lrrrr")]
    if name == "las":
        growth = (r["rss_after"] - r["rss_before"]) / MIB
        return ["## A LAS announcing 0xFFFFFFFF VLRs", "",
                (f"A {r['bytes']:,}-byte LAS 1.2 (laspy-written, 100 points) whose `number_of_vlrs` is 0xFFFFFFFF,"
                 f" sent {r['requests']} times to each upload path after one warm-up request, default settings."), "",
                *table(["path", "answers", "median", "max"],
                       [[f"`POST {p['path']}`" + (" (admin)" if p["admin"] else ""), p["answers"],
                         f"{p['median_ms']:.1f} ms", f"{p['max_ms']:.1f} ms"] for p in r["paths"]], align="llrr"),
                "",
                (f"Server RSS {mib(r['rss_before'])} before the {r['requests'] * len(r['paths'])} requests,"
                 f" {mib(r['rss_after'])} after: {growth:+.1f} MiB (target: <= 50 MiB). The answer: `{r['message']}`")]
    if name == "deadline":
        return ["## A legal upload slower than the decode deadline", "",
                (f"An ASCII PLY of {r['points']:,} points ({r['bytes']:,} bytes, inside every limit) to `/v1/encode`,"
                 " under a short VXP_DECODE_SECONDS and under the default; server RSS before and after, the server"
                 " and its decode workers together (sampled), and the status of the next request."), "",
                *table(["VXP_DECODE_SECONDS", "answer", "time", "server RSS before", "after",
                        "server + workers before", "peak", "after", "next request"],
                       [[f"{row['decode_seconds']:g}", row["status"], f"{row['seconds']:.2f} s",
                         mib(row["rss_before"]), mib(row["rss_after"]), mib(row["tree_before"]),
                         mib(row["tree_peak"]), mib(row["tree_after"]), row["next"]] for row in r["rows"]],
                       align="lrrrrrrrr"),
                "", *[f"- {row['decode_seconds']:g} s: `{row['message']}`" for row in r["rows"] if row["message"]]]
    if name == "png8":
        return [f"## {PNG_CLIENTS} concurrent {PNG_SIDE} x {PNG_SIDE} PNGs", "",
                (f"{PNG_CLIENTS} concurrent `/v1/encode` of one grey {PNG_SIDE} x {PNG_SIDE} PNG ({r['bytes']:,}"
                 f" bytes), VXP_DECODE_BUDGET_BYTES {mib(r['budget'])} (the default); the server's RSS before, its"
                 " peak (VmHWM) and after, and the server with its decode workers (sampled)."), "",
                *table(["VXP_DECODE_WORKERS", "answers", "503s with Retry-After", "time", "server RSS before",
                        "server peak", "after", "server + workers before", "peak"],
                       [[row["workers"], row["answers"], "yes" if row["retry_after"] else "no",
                         f"{row['seconds']:.2f} s", mib(row["baseline"]), mib(row["peak"]), mib(row["after"]),
                         mib(row["tree_baseline"]), mib(row["tree_peak"])] for row in r["rows"]],
                       align="rllrrrrrr")]
    if name == "overhead":
        workers, bare = r["settings"]
        return ["## What decoding in a worker costs a request", "",
                (f"Median of {r['requests']} `/v1/encode` of each input per server, two servers up at once and"
                 " measured in interleaved rounds."), "",
                *table(["input", f"{workers} workers", f"{bare} (in the request's thread)", "difference"],
                       [[row["input"], f"{row['median_ms'][str(workers)]:.2f} ms",
                         f"{row['median_ms'][str(bare)]:.2f} ms",
                         f"{row['median_ms'][str(workers)] - row['median_ms'][str(bare)]:+.2f} ms"]
                        for row in r["rows"]], align="lrrr")]
    if name == "bomb":
        return ["## A gzip bomb to places/bulk", "",
                (f"A tar.gz of {r['bytes']:,} bytes holding one member of {r['member']:,} zero bytes and a places.csv,"
                 " submitted to `POST /v1/maps/m/places/bulk` (admin)."), "",
                *table(["answer", "time"], [[r["status"], f"{r['seconds']:.2f} s"]], align="rr"), "",
                f"The answer: `{r['message']}`"]
    if name == "integrity":
        steps = [("descriptors_plain", "`Store.descriptors()` as before checksums (a plain read of the blobs)"),
                 ("descriptors_verified", "`Store.descriptors()` with each row's CRC-32 and finiteness checked"),
                 ("damaged_places", "`Store.damaged_places()`, the scan a load runs"),
                 ("rebuild", "whole rebuild of the exact index (verified read + build)"),
                 ("load_plain", "`MapIndex.load` as before checksums (read the file, compare ids)"),
                 ("sha256", f"SHA-256 of the {r['index_bytes'] / 1e6:.0f} MB index file"),
                 ("load_verified", "`MapIndex.load` now (the record's scan, the file's SHA-256 and sidecar, ids)")]
        return ["## Integrity", "",
                (f"What the checksums cost at {r['places']:,} places of {r['dim']}-d descriptors, exact index, in this"
                 " process (service.store, service.index; no server): the best of 5 runs (3 for the last four)."), "",
                *table(["step", "seconds"], [[text, f"{r[key]:.2f}"] for key, text in steps], align="lr")]
    raise ValueError(f"unknown scenario {name!r}")


def report(results: dict[str, dict], header: list[str]) -> list[str]:
    lines = ["# Service faults: hostile input, corrupted files, a full disk (issue 34)", "", *header]
    for name, figures in results.items():
        lines += ["", *section(name, figures)]
    return lines


def run(args: argparse.Namespace) -> int:
    results = {}
    for name in args.scenarios:
        print(f"vxp bench faults: {name}", flush=True)
        results[name] = SCENARIOS[name](args)
    source = load_manifest(args.artifacts)
    line = command("vxp bench faults --artifacts", args.artifacts, "--scenarios", " ".join(args.scenarios),
                   "--requests", args.requests, "--encodes", args.encodes, "--places", args.places, "--out", args.out)
    header = [f"Written by `{line}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", "",
              (f"Machine: {machine()}. Server: `python -m service` (what `vxp serve` runs) on loopback over"
               f" {relative(args.artifacts)} (model {source.model_hash[:12]}), a fresh temporary store per scenario,"
               " default settings but those named; the client is this process, on the same machine.")]
    print(write_report(args.out, report(results, header)))
    return 0
