"""`vxp bench service --http --soak-seconds`: the RSS sampler (/proc read on given files), the soak's figures
(spread and least-squares growth after the first minute) on given samples, the report, and one short soak against a
real server process (the tiny test encoders)."""

from __future__ import annotations

import argparse
import re

import pytest

from model.errors import VxpError
from tests.service.conftest import build_artifacts
from vxp.bench.load import Outcome, path_settings
from vxp.bench.soak import client_kinds, descendants, parents, report, run, summarise, tree_rss_mib, vmrss_mib

STATUS = "Name:\tpython\nState:\tS (sleeping)\nVmPeak:\t  900000 kB\nVmRSS:\t  524288 kB\nThreads:\t44\n"


def test_vmrss_is_read_from_a_status_file_in_mib() -> None:
    assert vmrss_mib(STATUS) == 512.0
    assert vmrss_mib("Name:\tkworker\nState:\tI (idle)\n") == 0.0  # a kernel thread has no VmRSS line
    with pytest.raises(ValueError, match="expected kB"):
        vmrss_mib("VmRSS:\t 12 MB\n")


def test_the_tree_of_a_process_is_it_and_every_process_under_it() -> None:
    tree = {2: 1, 3: 2, 4: 2, 5: 3, 6: 1, 7: 99}
    assert descendants(2, tree) == [2, 3, 4, 5]
    assert descendants(5, tree) == [5]
    assert descendants(42, tree) == [42]  # gone or childless: itself


def _proc(root, pid: int, parent: int, rss_kib: int | None, name: str = "python") -> None:
    folder = root / str(pid)
    folder.mkdir()
    # the name in parentheses may hold spaces and parentheses; the parent's pid is the 4th field
    (folder / "stat").write_text(f"{pid} ({name}) S {parent} {pid} {pid} 0 -1 4194560 0 0\n")
    (folder / "status").write_text(f"Name:\t{name}\nVmRSS:\t{rss_kib} kB\n" if rss_kib is not None else "Name:\tx\n")


def test_the_rss_of_a_server_sums_its_worker_processes(tmp_path) -> None:
    _proc(tmp_path, 10, 1, 204800)  # the server, 200 MiB
    _proc(tmp_path, 11, 10, 51200, name="vxp (decode) worker")  # a worker, 50 MiB
    _proc(tmp_path, 12, 11, 1024)  # the worker's child, 1 MiB
    _proc(tmp_path, 13, 1, 999999)  # not under the server
    _proc(tmp_path, 14, 10, None)  # a zombie child: no VmRSS
    (tmp_path / "self").mkdir()  # not a process folder
    assert parents(tmp_path) == {10: 1, 11: 10, 12: 11, 13: 1, 14: 10}
    assert tree_rss_mib(10, tmp_path) == 251.0


def test_the_soak_figures_are_taken_after_the_first_minute() -> None:
    # 300 MiB at start, +100 MiB in the warm-up, then 2 MiB a minute exactly (and one jump of noise at 150 s)
    samples = [(0.0, 300.0), (30.0, 380.0)] + [(t, 400.0 + 2.0 * (t - 60) / 60) for t in range(60, 661, 30)]
    samples[samples.index((150.0, 403.0))] = (150.0, 410.0)
    s = summarise(samples)
    assert (s.start, s.at_warm_up, s.end) == (300.0, 400.0, 420.0)
    assert s.spread == 20.0 and s.flat  # 400 .. 420
    clean = summarise([x for x in samples if x[0] != 150.0])
    assert clean.growth_per_minute == pytest.approx(2.0)
    assert summarise([(0.0, 1.0), (60.0, 2.0), (120.0, 24.0)]).flat is False
    short = summarise([(0.0, 300.0), (10.0, 350.0)])  # shorter than a minute: the last sample stands for it
    assert (short.at_warm_up, short.spread) == (350.0, 0.0) and short.growth_per_minute != short.growth_per_minute
    with pytest.raises(ValueError, match="no RSS sample"):
        summarise([])


def test_the_clients_mix_the_kinds_in_turn() -> None:
    assert client_kinds(["image", "cloud", "descriptor"], 7) == ["image", "cloud", "descriptor"] * 2 + ["image"]
    assert client_kinds(["cloud"], 2) == ["cloud", "cloud"]


def test_the_report_s_figures_are_the_samples_and_outcomes_arithmetic() -> None:
    samples = [(0.0, 300.0), (60.0, 400.0), (120.0, 401.0), (180.0, 404.0)]
    ok = Outcome(latencies=[0.01, 0.02, 0.03], seconds=2.0)
    failed = Outcome(latencies=[0.1], errors={"503": 2, "ReadTimeout": 1}, seconds=2.0)
    text = report({"new": ({"image": ok}, samples), "old": ({"cloud": failed}, samples)}, ["header line"], "s.png")
    lines = text.splitlines()
    assert lines[2] == "header line"
    # growth: the slope of 400, 401, 404 over minutes 1, 2, 3 is 2.0 MiB a minute; 4 MiB spread
    assert "| new | 4 | 300.0 | 400.0 | 404.0 | 4.0 | +2.00 | yes |" in lines
    assert "| old | 4 | 300.0 | 400.0 | 404.0 | 4.0 | +2.00 | no |" in lines  # flat, but requests failed
    assert "| new | image | 3 | 0 | 1.5 | 20 | 30 |" in lines
    assert "| old | cloud | 4 | 2 x 503, 1 x ReadTimeout | 0.5 | 100 | 100 |" in lines
    assert lines[-1] == "![server RSS against time](s.png)"


def test_a_path_may_set_the_allocator_s_and_python_s_environment() -> None:
    assert path_settings("arena2:MALLOC_ARENA_MAX=2") == ("arena2", {"MALLOC_ARENA_MAX": "2"})
    assert path_settings("main:PYTHONSAFEPATH=1,PYTHONPATH=/src/main") == (
        "main", {"PYTHONSAFEPATH": "1", "PYTHONPATH": "/src/main"})
    with pytest.raises(VxpError, match="MALLOC_"):
        path_settings("x:LD_PRELOAD=/lib/evil.so")


def test_a_soak_needs_a_server_of_its_own() -> None:
    args = argparse.Namespace(url="http://127.0.0.1:8000", artifacts=None, soak_seconds=60.0, rss_every=10.0)
    with pytest.raises(VxpError, match="needs --artifacts"):
        run(args)
    args = argparse.Namespace(url=None, artifacts="x", soak_seconds=60.0, rss_every=0.0)
    with pytest.raises(VxpError, match="must be positive"):
        run(args)


@pytest.mark.slow
def test_a_short_soak_writes_its_report_and_figure(tmp_path) -> None:
    """The report's shape from a real server: its RSS row, a requests row per kind with no error, the figure."""
    from vxp.cli import main

    artifacts = build_artifacts(tmp_path / "artifacts")
    out = tmp_path / "soak.md"
    assert main(["bench", "service", "--http", "--artifacts", str(artifacts), "--soak-seconds", "3", "--rss-every",
                 "1", "--clients", "3", "--places", "3", "--image-size", "640x360", "--paths", "new",
                 "--out", str(out)]) == 0
    text = out.read_text()
    number = r"\d+\.\d"
    assert re.search(rf"^\| new \| \d+ \| {number} \| {number} \| {number} \| {number} \| \+?nan \| yes \|$", text,
                     re.MULTILINE), text
    for kind in ("image", "cloud", "descriptor"):
        assert re.search(rf"^\| new \| {kind} \| \d+ \| 0 \| {number} \| \d+ \| \d+ \|$", text, re.MULTILINE), text
    assert (tmp_path / "soak.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Clients: 1 image, 1 cloud, 1 descriptor." in text
