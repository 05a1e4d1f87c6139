"""`vxp bench service`: retrieval-service speed, written to benchmarks/service.md.

Two parts (with --http instead: the load test of vxp/bench/load.py). (1) FAISS search time per query (one query at
a time, as the service searches) for maps of synthetic descriptors, exact vs HNSW vs IVF as the service builds them,
and their recall@1 against exact, for the service's search breadth (efSearch, nprobe) and a sweep around it from the
same index, which is how those defaults are chosen. (2) With --artifacts: end-to-end HTTP query latency (p50/p95)
for image and cloud queries and the throughput of concurrent clients, against a server started on loopback over a
temporary store.

Synthetic descriptors are clustered (places seen again look alike): 1 centre per 20 places plus noise, and each
query is a stored descriptor perturbed by noise, like a revisit.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import faiss
import numpy as np
from tqdm import tqdm

from common.report import command, relative, table, write_report
from model.errors import VxpError
from service.encoders import load_manifest
from service.index import HNSW_EF_SEARCH, INDEX_KINDS, IVF_NPROBE, build_index, set_search_parameters
from service.settings import Settings
from vxp.bench import machine, soak
from vxp.bench.load import (
    KINDS,
    PATHS,
    bare_ms,
    fill_map,
    free_port,
    image_size,
    local_server,
    measure,
    path_settings,
    query_files,
)
from vxp.bench.load import report as load_report

PLACES_PER_CLUSTER = 20
EF_SEARCH_SWEEP = (64, 128, 256, 512)
NPROBE_SWEEP = (16, 32, 64, 128, 256)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="10000,100000,1000000", help="map sizes (comma separated)")
    parser.add_argument("--dim", type=int, default=256, help="descriptor dimension (the paper's 256)")
    parser.add_argument("--queries", type=int, default=500, help="queries per map size")
    parser.add_argument("--threads", type=int, default=1, help="FAISS threads (OpenMP)")
    parser.add_argument("--artifacts", type=Path, help="artifact folder; with it, HTTP latency is measured too")
    parser.add_argument("--http-queries", type=int, default=100, help="HTTP queries per modality")
    parser.add_argument("--clients", type=int, default=8, help="concurrent HTTP clients for the throughput run")
    parser.add_argument("--out", type=Path, help="report (default benchmarks/service.md; --http: service-load.md;"
                        " --soak-seconds: service-soak.md)")
    load = parser.add_argument_group("load test (--http)")
    load.add_argument("--http", action="store_true",
                      help="load-test the service over HTTP instead: a server per --paths on loopback (--artifacts),"
                      " or the running one at --url")
    load.add_argument("--url", help="a running service to drive (with --map: a map of it to query)")
    load.add_argument("--map", default="bench", help="the map queried (created and filled when the server is ours)")
    load.add_argument("--paths", nargs="+", type=path_settings, default=[path_settings(p) for p in PATHS],
                      metavar="PATH", help="service settings to compare: new (the defaults), old (whole JPEG decode, 4"
                      " threads, spinning ONNX threads, OpenMP's default wait policy, no micro-batching, h11 and"
                      " asyncio) or LABEL:VXP_SETTING=VALUE,--SERVE_OPTION=VALUE[,...] (MALLOC_*, OMP_*, PYTHON*"
                      " variables too)"
                      " (default: new old)")
    load.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS), help="query kinds")
    load.add_argument("--seconds", type=float, default=60.0, help="seconds of load per path and kind")
    load.add_argument("--lone", type=int, default=30, help="requests one at a time per path and kind, first")
    load.add_argument("--image-size", type=image_size, default=(1600, 900), metavar="WxH",
                      help="size of the JPEG photo queries (default 1600x900)")
    load.add_argument("--places", type=int, default=100, help="cloud places in the map the server is filled with")
    soak = parser.add_argument_group("soak test (--http --soak-seconds; vxp/bench/soak.py)")
    soak.add_argument("--soak-seconds", type=float,
                      help="instead of the load test: --clients clients, a mix of --kinds, for this long against a"
                      " server per --paths, its RSS sampled (report default benchmarks/service-soak.md)")
    soak.add_argument("--rss-every", type=float, default=10.0, help="seconds between the soak's RSS samples")


def synthetic(n: int, dim: int, queries: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(max(1, n // PLACES_PER_CLUSTER), dim)).astype(np.float32)
    base = centres[rng.integers(0, len(centres), n)] + 0.3 * rng.normal(size=(n, dim)).astype(np.float32)
    picks = rng.integers(0, n, queries)
    query = base[picks] + 0.1 * rng.normal(size=(queries, dim)).astype(np.float32)
    return base, query


def _settings(kind: str) -> list[tuple[str, dict[str, int]]]:
    """(label, set_search_parameters arguments) per search breadth measured for an index kind."""
    if kind == "hnsw":
        return [(f"efSearch {ef}" + (" (service)" if ef == HNSW_EF_SEARCH else ""), {"ef_search": ef})
                for ef in sorted({*EF_SEARCH_SWEEP, HNSW_EF_SEARCH})]
    if kind == "ivf":
        return [(f"nprobe {n}" + (" (service)" if n == IVF_NPROBE else ""), {"nprobe": n})
                for n in sorted({*NPROBE_SWEEP, IVF_NPROBE})]
    return [("", {})]


def faiss_rows(sizes: list[int], dim: int, queries: int) -> list[dict[str, object]]:
    rows = []
    for n in sizes:
        base, query = synthetic(n, dim, queries)
        ids = np.arange(1, n + 1, dtype=np.int64)
        truth = None
        for kind in INDEX_KINDS:
            start = time.perf_counter()
            index = build_index(kind, dim, ids, base)
            build = time.perf_counter() - start
            name = type(faiss.downcast_index(index.index)).__name__
            settings = _settings(kind) if name != "IndexFlatL2" else [("", {})]  # small IVF maps are exact
            for label, parameters in settings:
                set_search_parameters(index, **parameters)
                found = np.empty(queries, dtype=np.int64)
                times = np.empty(queries)
                for i in tqdm(range(queries), desc=f"{kind} {label} n={n}", leave=False):
                    start = time.perf_counter()
                    found[i] = index.search(query[i : i + 1], 1)[1][0, 0]
                    times[i] = time.perf_counter() - start
                if kind == "exact":
                    truth = found.copy()
                recall = float((found == truth).mean())
                rows.append({"places": n, "kind": kind, "setting": label, "build_s": build, "index": name,
                             "p50_ms": 1e3 * np.percentile(times, 50), "p95_ms": 1e3 * np.percentile(times, 95),
                             "recall": recall})
                tqdm.write(f"{kind} {label} n={n}: build {build:.1f} s, p50 {rows[-1]['p50_ms']:.3f} ms,"
                           f" recall@1 {recall:.3f}")
            del index
    return rows


def http_rows(artifacts: Path, http_queries: int, clients: int) -> list[dict[str, object]]:
    """Latency and throughput over loopback against a fresh server process with a 200-place cloud map."""
    import httpx
    from PIL import Image

    manifest = load_manifest(artifacts)
    box, encoder = manifest.cloud_encoder.point_cloud_range, manifest.image_encoder
    low, high = np.array(box[:3]), np.array(box[3:])

    def image(i: int) -> bytes:
        pixels = np.random.default_rng(i).integers(0, 256, (encoder.height, encoder.width, 3), np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(pixels).save(buffer, format="JPEG")
        return buffer.getvalue()

    def cloud(i: int) -> bytes:
        # Uniform points are the sparse convolutions' worst case (a real scan lies on surfaces and fills far fewer
        # voxels; benchmarks/encoders.md times real scans): an upper bound on the cloud query latency.
        points = np.random.default_rng(i).uniform(low, high, size=(20_000, 3)).astype(np.float32)
        return np.hstack([points, np.zeros((len(points), 1), np.float32)]).tobytes()  # KITTI .bin

    token = "bench-admin-token"
    headers = {"Authorization": f"Bearer {token}"}
    with tempfile.TemporaryDirectory(prefix="vxp-bench-") as store:
        # A separate process, so the clients' threads do not share the server's interpreter lock.
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "VXP_ADMIN_TOKEN": token}
        server = subprocess.Popen([sys.executable, "-m", "service", "--artifacts", str(artifacts), "--store", store,
                                   "--port", str(port), "--log-level", "warning"], env=env)
        try:
            with httpx.Client(base_url=url, timeout=60) as client:
                _wait_ready(client, server)
                client.post("/v1/maps", json={"name": "bench", "modality": "cloud"}, headers=headers).raise_for_status()
                rng = np.random.default_rng(0)
                for i in tqdm(range(200), desc="filling the map", leave=False):
                    client.post("/v1/maps/bench/places", files={"file": ("c.bin", cloud(i))},
                                data={"northing": float(rng.uniform(0, 1000)), "easting": 0.0},
                                headers=headers).raise_for_status()
                rows = []
                worst_cloud = ("cloud (.bin, 20k points uniform in the range box: the worst case,"
                               " ~every point its own voxel)")
                for modality, make in (("image (JPEG)", image), (worst_cloud, cloud)):
                    files = [make(10_000 + i) for i in range(http_queries)]
                    times = [_timed_query(client, data) for data in tqdm(files, desc=modality, leave=False)]
                    rows.append({"query": modality, "p50_ms": 1e3 * np.percentile(times, 50),
                                 "p95_ms": 1e3 * np.percentile(times, 95),
                                 "qps": len(files) / _throughput(url, files, clients)})
        finally:
            server.terminate()
            server.wait(timeout=60)
    return rows


def _wait_ready(client, server: subprocess.Popen) -> None:
    import httpx

    while True:
        if server.poll() is not None:
            raise RuntimeError("the benchmark server exited during start-up")
        try:
            if client.get("/v1/ready").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)


def _timed_query(client, data: bytes) -> float:
    start = time.perf_counter()
    client.post("/v1/maps/bench/query", files={"file": ("q", data)}, data={"k": 5}).raise_for_status()
    return time.perf_counter() - start


def _throughput(url: str, files: list[bytes], clients: int) -> float:
    """Seconds for `clients` threads, each with its own keep-alive connection, to send all the queries."""
    import httpx

    local = threading.local()

    def one(data: bytes) -> float:
        if not hasattr(local, "client"):
            local.client = httpx.Client(base_url=url, timeout=60)
        return _timed_query(local.client, data)

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(one, files))
    return time.perf_counter() - start


def report(faiss_table: list[dict[str, object]], http_table: list[dict[str, object]], args: argparse.Namespace) -> str:
    line = command("vxp bench service --sizes", args.sizes, "--dim", args.dim, "--queries", args.queries, "--threads",
                   args.threads, *(["--artifacts", args.artifacts] if args.artifacts else []))
    lines = ["# Retrieval service benchmark", "",
             f"Written by `{line}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, CPU only.", "",
             "## FAISS search per query (one query at a time, synthetic clustered descriptors)", "",
             "Target: a 1M-place map answers in <= 5 ms per query (search alone) with recall@1 >= 0.99 vs exact.", "",
             ("Each index is built once; the search breadth is then varied on it"
              " (\"(service)\": the service's setting)."), "",
             *table(["places", "kind", "FAISS index", "search breadth", "build s", "p50 ms", "p95 ms",
                     "recall@1 vs exact"],
                    [[f"{row['places']:,}", row["kind"], row["index"], row["setting"], f"{row['build_s']:.1f}",
                      f"{row['p50_ms']:.3f}", f"{row['p95_ms']:.3f}", f"{row['recall']:.3f}"] for row in faiss_table],
                    align="rlllrrrr")]
    lines += ["", "## End-to-end HTTP query over loopback (encode + search + JSON), 200-place cloud map", ""]
    if args.artifacts:
        source = json.loads((args.artifacts / "manifest.json").read_text()).get("source", {})
        lines += [(f"Artifacts: run `{source.get('run', '?')}` ({relative(args.artifacts)}); one server process,"
                   " VXP_THREADS default; latency is sequential, throughput from concurrent clients each on its own"
                   " connection."),
                  ""]
    if http_table:
        lines += table(["query", "p50 ms", "p95 ms", f"throughput with {args.clients} clients, queries/s"],
                       [[row["query"], f"{row['p50_ms']:.1f}", f"{row['p95_ms']:.1f}", f"{row['qps']:.1f}"]
                        for row in http_table], align="lrrr")
    else:
        lines.append("Not measured: run with `--artifacts DIR` (an artifact folder written by `vxp export`).")
    return "\n".join(lines)


def run_http(args: argparse.Namespace) -> int:
    """The load test: per path a fresh server (or the one at --url), the same inputs, the report."""
    if args.url is None and args.artifacts is None:
        raise VxpError("--http needs --artifacts DIR (servers are started here) or --url URL (a running service)")
    files = query_files(args.image_size)
    out = args.out or Path("benchmarks/service-load.md")
    results = {}
    if args.url is not None:
        import httpx

        dim = httpx.get(f"{args.url}/v1/ready", timeout=30).json().get("descriptor_dim", 256)
        results["running"] = measure(args.url, args.kinds, files, dim, args.map, args.clients, args.seconds, args.lone)
        bare: dict[str, dict[str, tuple[float, float]]] = {}
        server = f"the running service at {args.url}, map `{args.map}`"
    else:
        manifest = load_manifest(args.artifacts)
        bare, threads = {}, {}
        for path, env in args.paths:
            # the settings the path's server reads, parsed as the server parses them
            settings = Settings.from_env({**os.environ, **env, "VXP_ARTIFACTS": str(args.artifacts), "VXP_STORE": "."})
            threads[path] = settings.threads
            with local_server(args.artifacts, env, free_port()) as (url, pid):
                fill_map(url, args.map, args.places)
                results[path] = measure(url, args.kinds, files, manifest.descriptor_dim, args.map, args.clients,
                                        args.seconds, args.lone, pid)
            bare[path] = bare_ms(args.artifacts, files, settings)
        source = json.loads((args.artifacts / "manifest.json").read_text()).get("source", {}).get("run", "?")
        counts = ", ".join(f"{path} {n}" for path, n in threads.items())
        server = (f"a server process per path on loopback, artifacts {relative(args.artifacts)} (run `{source}`),"
                  f" intra-op threads {counts}, a cloud map of {args.places} places (the KITTI scans turned and"
                  " thinned)")
    paths = ", ".join(f"{p} ({' '.join(f'{k}={v}' for k, v in env.items()) or 'defaults'})"
                      for p, env in (args.paths if args.url is None else []))
    header = [f"Command: `vxp bench service --http {' '.join(_load_options(args))}`",
              f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; machine: {machine()}.",
              (f"Server: {server}. Load generator: this benchmark's process (asyncio, one connection per client),"
               " on the same machine."),
              f"Paths: {paths or 'the running service'}.",
              (f"Queries: image, the 3 KITTI frames and their mirror images as {args.image_size[0]} x"
               f" {args.image_size[1]} JPEG (quality 90); cloud, the 3 KITTI scans (.bin, xyzi); descriptor, random"
               " vectors; k = 5.")]
    print(write_report(out, load_report(results, bare, header, args.clients, args.seconds)))
    return 0


def _load_options(args: argparse.Namespace) -> list[str]:
    options = [f"--url {args.url} --map {args.map}" if args.url else command("--artifacts", args.artifacts)]
    options += [f"--clients {args.clients}", f"--seconds {args.seconds:g}", f"--lone {args.lone}",
                f"--image-size {args.image_size[0]}x{args.image_size[1]}", f"--kinds {' '.join(args.kinds)}"]
    if not args.url:
        options += ["--paths " + " ".join(p if p in PATHS and env == PATHS[p] else
                                          f"{p}:{','.join(f'{k}={v}' for k, v in env.items())}"
                                          for p, env in args.paths),
                    f"--places {args.places}"]
    return options + ([command("--out", args.out)] if args.out else [])


def run(args: argparse.Namespace) -> int:
    if args.http and args.soak_seconds is not None:
        return soak.run(args)
    if args.http:
        return run_http(args)
    args.out = args.out or Path("benchmarks/service.md")
    faiss.omp_set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    faiss_table = faiss_rows(sizes, args.dim, args.queries)
    http_table = http_rows(args.artifacts, args.http_queries, args.clients) if args.artifacts else []
    print(write_report(args.out, report(faiss_table, http_table, args)))
    return 0
