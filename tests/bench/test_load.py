"""`vxp bench service --http`: the load test against real server processes (the tiny test encoders), both paths,
every query kind, with the server's breakdown; bounded to a few seconds of load."""

from __future__ import annotations

import re

import pytest

from model.errors import VxpError
from tests.service.conftest import build_artifacts
from vxp.bench.load import PATHS, Outcome, image_size, path_settings, report

NUMBER = r"\d+\.\d"  # a figure rounded to 0.1
STAGES = " / ".join([rf"(?:{NUMBER}|-)"] * 6)  # parse / read / decode / encode / search / serialise


@pytest.mark.slow
def test_the_load_report_has_every_path_and_kind_without_errors(tmp_path) -> None:
    """The report's shape from real servers: a lone row and a load row per path and kind, no failed request, each
    figure a number (what the figures are depends on the machine; their arithmetic is checked on given figures)."""
    from vxp.cli import main

    artifacts = build_artifacts(tmp_path / "artifacts")
    out = tmp_path / "load.md"
    assert main(["bench", "service", "--http", "--artifacts", str(artifacts), "--clients", "2", "--seconds", "1",
                 "--lone", "2", "--places", "3", "--image-size", "640x360", "--out", str(out)]) == 0
    text = out.read_text()
    for path in ("new", "old"):
        for kind in ("image", "cloud", "descriptor"):
            rows = [line for line in text.splitlines() if line.startswith(f"| {path} | {kind} |")]
            assert len(rows) == 2, rows
            bare = rf"{NUMBER} \| {NUMBER} \| {NUMBER}x \| {NUMBER}x" if kind != "descriptor" else r"- \| - \| - \| -"
            # lone: 2 requests, each searched, files encoded and descriptors not; the server's CPU per request
            encode = "-" if kind == "descriptor" else NUMBER
            searched = rf"(?:{NUMBER}|-) / (?:{NUMBER}|-) / (?:{NUMBER}|-) / {encode} / {NUMBER} / (?:{NUMBER}|-)"
            assert re.fullmatch(rf"\| {path} \| {kind} \| 2 \| {NUMBER} \| {NUMBER} \| {bare} \| {searched} \|"
                                rf" {NUMBER} \|", rows[0]), rows[0]
            # under load: no error; requests/s, percentiles, stages, server and load generator CPU
            assert re.fullmatch(rf"\| {path} \| {kind} \| \d+ \| 0 \| {NUMBER} \| ((?:\d+|nan) \| ){{3}}{STAGES} \|"
                                rf" (?:{NUMBER}|-) \| (?:{NUMBER}|-) \|", rows[1]), rows[1]
    assert "- image:" in text and "640 x 360 JPEG" in text


def test_the_report_s_figures_are_the_measurements_arithmetic() -> None:
    """report() on given measurements: percentiles, the bare decode and encode and p50 against them, the stages,
    CPU per request, requests/s and the new path's throughput against the old."""
    stages = [{"parse": 0.5, "read": 0.2, "decode": 3.0, "encode": 6.0, "search": 0.1, "serialise": 0.3},
              {"parse": 0.5, "read": 0.4, "decode": 5.0, "encode": 10.0, "search": 0.3, "serialise": 0.1}]
    lone = Outcome(latencies=[0.010, 0.020, 0.030], stages=stages, server_cpu=0.06, client_cpu=0.03)
    loaded = Outcome(latencies=[0.01 * (i + 1) for i in range(11)], errors={"503": 2}, seconds=2.0, server_cpu=0.13,
                     client_cpu=0.026)
    old = Outcome(latencies=[0.05] * 4, seconds=2.0, server_cpu=None, client_cpu=0.004)
    results = {"new": {"image": (lone, loaded)}, "old": {"image": (lone, old)}}
    text = report(results, {"new": {"image": (2.0, 8.0)}}, ["header line"], clients=2, seconds=2.0)
    lines = text.splitlines()
    assert lines[2] == "header line"
    # p50 20 ms, p95 29 ms; 20 / 8 = 2.5x the bare encode, 20 / (2 + 8) = 2.0x the floor; 60 ms CPU over 3 requests
    server = "0.5 / 0.3 / 4.0 / 8.0 / 0.2 / 0.2"  # the mean of each stage over the two requests that report them
    assert f"| new | image | 3 | 20.0 | 29.0 | 2.0 | 8.0 | 2.5x | 2.0x | {server} | 20.0 |" in lines
    assert f"| old | image | 3 | 20.0 | 29.0 | - | - | - | - | {server} | 20.0 |" in lines
    # 11 successes in 2 s: 5.5 requests/s (p50 60, p95 105, p99 109 ms); 13 requests in all, 130 ms server and 26 ms
    # generator CPU over them
    assert "| new | image | 13 | 2 x 503 | 5.5 | 60 | 105 | 109 | - / - / - / - / - / - | 10.0 | 2.0 |" in lines
    assert "| old | image | 4 | 0 | 2.0 | 50 | 50 | 50 | - / - / - / - / - / - | - | 1.0 |" in lines
    assert lines[-1] == "- image: 2.75x"  # 5.5 against 2.0 requests/s


def test_paths_are_named_or_spelled_out() -> None:
    assert path_settings("old") == ("old", PATHS["old"])
    assert path_settings("w2:VXP_BATCH_WINDOW_MS=2,VXP_IMAGE_BATCH=4") == (
        "w2", {"VXP_BATCH_WINDOW_MS": "2", "VXP_IMAGE_BATCH": "4"})
    assert path_settings("h11:--http=h11") == ("h11", {"--http": "h11"})
    for bad in ("fast", "w2:", "w2:BATCH=1", "w2:VXP_IMAGE_BATCH"):
        with pytest.raises(VxpError, match="expected new, old or LABEL:VXP_SETTING=VALUE"):
            path_settings(bad)


def test_a_bad_image_size_is_refused() -> None:
    assert image_size("1600x900") == (1600, 900)
    with pytest.raises(VxpError, match="expected WIDTHxHEIGHT"):
        image_size("large")
    with pytest.raises(VxpError, match="must be positive"):
        image_size("0x10")
