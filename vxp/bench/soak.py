"""`vxp bench service --http --soak-seconds S`: a soak test of the retrieval service's memory, written to
benchmarks/service-soak.md (and its figure, service-soak.png, next to it).

Per --paths entry, a server process on loopback over a fresh store with a cloud map of --places places, then
--clients concurrent clients for S seconds, each with its own connection, sending back to back a mix of the query
kinds (client i sends kind i mod the number of --kinds). Meanwhile the server's resident memory is sampled every
--rss-every seconds: VmRSS from /proc/PID/status of the server process and of every process under it (worker
processes count). Reported per path: RSS at the start, at the end of the first minute (the warm-up: thread pools,
allocator arenas, first-use caches) and at the end; after the first minute, the spread (max - min) and the growth
per minute (the least-squares slope of the samples); requests and errors per kind. The paths run one after the
other, so a path compares with another of the same run only.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from common.report import command, relative, table, write_report
from model.errors import VxpError
from model.figures import save_png
from service.encoders import load_manifest
from vxp.bench import machine
from vxp.bench.load import PATHS, Outcome, Prepared, fill_map, free_port, local_server, prepared_requests, query_files

WARM_UP_S = 60.0  # the first minute: RSS after it is the steady state the target is about
TARGET_SPREAD_MIB = 20.0  # issue 34: RSS after the first minute flat within 20 MiB, 0 errors
PROC = Path("/proc")

Sample = tuple[float, float]  # seconds since the load started, RSS MiB


def vmrss_mib(status: str) -> float:
    """The VmRSS of a /proc/PID/status text, in MiB (0 when the process has none: a zombie, a kernel thread)."""
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            value, unit = line.split()[1:3]
            if unit != "kB":
                raise ValueError(f"VmRSS in {unit!r}, expected kB")
            return int(value) / 1024
    return 0.0


def descendants(pid: int, parents: Mapping[int, int]) -> list[int]:
    """`pid` and every process under it (children, their children ...), given each process's parent."""
    children: dict[int, list[int]] = {}
    for child, parent in parents.items():
        children.setdefault(parent, []).append(child)
    tree, todo = [], [pid]
    while todo:
        current = todo.pop(0)
        tree.append(current)
        todo += sorted(children.get(current, []))
    return tree


def parents(proc: Path = PROC) -> dict[int, int]:
    """Each running process's parent, from /proc/PID/stat (processes that end while this reads are skipped)."""
    out = {}
    for entry in proc.iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rpartition(")")[2].split()
            except OSError:
                continue
            out[int(entry.name)] = int(fields[1])  # the field after the state: the parent's pid
    return out


def tree_rss_mib(pid: int, proc: Path = PROC) -> float:
    """The summed VmRSS of `pid` and the processes under it, in MiB."""
    total = 0.0
    for member in descendants(pid, parents(proc)):
        try:
            total += vmrss_mib((proc / str(member) / "status").read_text())
        except OSError:  # it ended meanwhile
            continue
    return total


@dataclass(frozen=True)
class Summary:
    """The RSS figures of one soak (MiB; growth in MiB per minute)."""

    start: float
    at_warm_up: float  # the first sample at or after the first minute
    end: float
    spread: float  # max - min of the samples from the first minute on
    growth_per_minute: float  # least-squares slope of those samples (nan with fewer than two)

    @property
    def flat(self) -> bool:
        return self.spread <= TARGET_SPREAD_MIB


def summarise(samples: Sequence[Sample], warm_up_s: float = WARM_UP_S) -> Summary:
    """The figures of a soak's RSS samples (time-ordered); `warm_up_s` splits off the warm-up (when the soak is
    shorter, the last sample stands for the steady state)."""
    if not samples:
        raise ValueError("no RSS sample")
    steady = [s for s in samples if s[0] >= warm_up_s] or [samples[-1]]
    t = np.array([s[0] for s in steady]) / 60.0
    rss = np.array([s[1] for s in steady])
    slope = float(np.polyfit(t, rss, 1)[0]) if len(steady) > 1 and np.ptp(t) > 0 else float("nan")
    return Summary(samples[0][1], steady[0][1], samples[-1][1], float(np.ptp(rss)), slope)


def client_kinds(kinds: Sequence[str], clients: int) -> list[str]:
    """The kind each client sends: client i sends kinds[i mod len(kinds)]."""
    return [kinds[i % len(kinds)] for i in range(clients)]


async def soak(url: str, requests: Mapping[str, list[Prepared]], clients: int, seconds: float, every: float,
               pid: int) -> tuple[dict[str, Outcome], list[Sample]]:
    """`clients` clients of the kinds of client_kinds for `seconds`, while the RSS of `pid` (and its children)
    is sampled every `every` seconds (and once at the end): the outcome per kind and the samples."""
    import httpx

    outcomes = {kind: Outcome() for kind in requests}
    samples: list[Sample] = []
    start = time.perf_counter()
    deadline = start + seconds

    async def client_loop(kind: str, offset: int) -> None:
        outcome, prepared = outcomes[kind], requests[kind]
        async with httpx.AsyncClient(base_url=url, timeout=60) as client:
            i = offset
            while time.perf_counter() < deadline:
                path, headers, body = prepared[i % len(prepared)]
                i += 1
                sent = time.perf_counter()
                try:
                    response = await client.post(path, content=body, headers=headers)
                    outcome.add(response.status_code, time.perf_counter() - sent, None)
                except httpx.HTTPError as err:
                    outcome.add(type(err).__name__, time.perf_counter() - sent, None)

    async def sampler() -> None:
        tick = 0
        while True:
            now = time.perf_counter()
            samples.append((now - start, tree_rss_mib(pid)))
            if now >= deadline:
                return
            tick += 1
            await asyncio.sleep(max(0.0, min(start + tick * every, deadline) - time.perf_counter()))

    loops = [client_loop(kind, i) for i, kind in enumerate(client_kinds(list(requests), clients))]
    await asyncio.gather(sampler(), *loops)
    for outcome in outcomes.values():
        outcome.seconds = time.perf_counter() - start
    return outcomes, samples


def draw(curves: Mapping[str, Sequence[Sample]], path: Path, warm_up_s: float = WARM_UP_S) -> Path:
    """The RSS curve of each path against minutes of load, the end of the warm-up marked."""
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for label, samples in curves.items():
        ax.plot([t / 60 for t, _ in samples], [rss for _, rss in samples], "-", marker=".", label=label)
    ax.axvline(warm_up_s / 60, color="grey", linestyle=":", label="end of the first minute")
    ax.set_xlabel("minutes of load")
    ax.set_ylabel("server RSS (MiB, VmRSS of its processes)")
    ax.set_title("Retrieval service memory under load")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def report(results: Mapping[str, tuple[dict[str, Outcome], list[Sample]]], header: Sequence[str], figure: str
           ) -> str:
    """The markdown report: per path the RSS figures, then the requests and errors per kind, then the figure."""
    lines = ["# Retrieval service memory under a soak (HTTP)", "", *header, "",
             "## Server RSS", "",
             (f"MiB, VmRSS of the server's processes. After the first minute: the spread (max - min) and the growth"
              f" per minute (least-squares slope) of the samples from 60 s on. Flat: the spread is within"
              f" {TARGET_SPREAD_MIB:g} MiB and no request failed (issue 34's target)."), ""]
    rows = []
    for path, (outcomes, samples) in results.items():
        s = summarise(samples)
        errors = sum(sum(o.errors.values()) for o in outcomes.values())
        rows.append([path, len(samples), f"{s.start:.1f}", f"{s.at_warm_up:.1f}", f"{s.end:.1f}", f"{s.spread:.1f}",
                     f"{s.growth_per_minute:+.2f}", "yes" if s.flat and not errors else "no"])
    lines += table(["path", "samples", "RSS at start", "RSS at 60 s", "RSS at the end", "max - min after 60 s",
                    "growth MiB/min after 60 s", "flat"], rows, align="lrrrrrrl")
    lines += ["", "## Requests", "", "Successful requests per second over the whole soak, per kind.", ""]
    rows = []
    for path, (outcomes, _) in results.items():
        for kind, o in outcomes.items():
            errors = ", ".join(f"{n} x {status}" for status, n in o.errors.items()) or "0"
            rate = len(o.latencies) / o.seconds if o.seconds else float("nan")
            rows.append([path, kind, len(o.latencies) + sum(o.errors.values()), errors, f"{rate:.1f}",
                         *(f"{o.percentile_ms(q):.0f}" for q in (50, 99))])
    lines += table(["path", "kind", "requests", "errors", "requests/s", "p50 ms", "p99 ms"], rows, align="llrlrrr")
    lines += ["", f"![server RSS against time]({figure})"]
    return "\n".join(lines) + "\n"


def options(args: argparse.Namespace) -> list[str]:
    """The soak's command-line options as a reader types them."""
    paths = " ".join(p if p in PATHS and env == PATHS[p] else f"{p}:{','.join(f'{k}={v}' for k, v in env.items())}"
                     for p, env in args.paths)
    return [command("--artifacts", args.artifacts), f"--soak-seconds {args.soak_seconds:g}",
            f"--rss-every {args.rss_every:g}", f"--clients {args.clients}", f"--kinds {' '.join(args.kinds)}",
            f"--image-size {args.image_size[0]}x{args.image_size[1]}", f"--places {args.places}", f"--paths {paths}",
            *([command("--out", args.out)] if args.out else [])]


def run(args: argparse.Namespace) -> int:
    """The soak of each path (a server of its own), the report and its figure."""
    if args.url is not None or args.artifacts is None:
        raise VxpError("--soak-seconds needs --artifacts DIR (the server is started here, to read its memory),"
                       " not --url")
    if args.soak_seconds <= 0 or args.rss_every <= 0:
        raise VxpError("--soak-seconds and --rss-every must be positive")
    out = args.out or Path("benchmarks/service-soak.md")
    manifest = load_manifest(args.artifacts)
    files = query_files(args.image_size)
    results = {}
    for path, env in args.paths:
        with local_server(args.artifacts, env, free_port()) as (url, pid):
            fill_map(url, args.map, args.places)
            requests = {kind: prepared_requests(kind, files, manifest.descriptor_dim, args.map) for kind in args.kinds}
            results[path] = asyncio.run(soak(url, requests, args.clients, args.soak_seconds, args.rss_every, pid))
        s = summarise(results[path][1])
        print(f"{path}: RSS {s.start:.1f} -> {s.at_warm_up:.1f} (60 s) -> {s.end:.1f} MiB, after 60 s spread"
              f" {s.spread:.1f} MiB, {s.growth_per_minute:+.2f} MiB/min")
    figure = draw({path: samples for path, (_, samples) in results.items()}, out.with_suffix(".png"))
    source = json.loads((args.artifacts / "manifest.json").read_text()).get("source", {}).get("run", "?")
    paths = ", ".join(f"{p} ({' '.join(f'{k}={v}' for k, v in env.items()) or 'defaults'})" for p, env in args.paths)
    each = client_kinds(args.kinds, args.clients)
    split = ", ".join(f"{each.count(kind)} {kind}" for kind in args.kinds)
    header = [f"Command: `vxp bench service --http {' '.join(options(args))}`",
              f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; machine: {machine()}.",
              (f"Server: a server process per path on loopback, artifacts {relative(args.artifacts)} (run"
               f" `{source}`), a cloud map of {args.places} places; load generator: this benchmark's process (asyncio,"
               f" one connection per client), on the same machine. Clients: {split}."),
              f"Paths: {paths}."]
    print(write_report(out, report(results, header, figure.name)))  # the figure lies next to the report
    return 0
