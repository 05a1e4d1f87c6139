"""`vxp bench service --http`: the load test against real server processes (the tiny test encoders), both paths,
every query kind, with the server's breakdown; bounded to a few seconds of load."""

from __future__ import annotations

import pytest

from model.errors import VxpError
from tests.service.conftest import build_artifacts
from vxp.bench.load import PATHS, image_size, path_settings


@pytest.mark.slow
def test_the_load_report_has_every_path_and_kind_without_errors(tmp_path) -> None:
    from vxp.cli import main

    artifacts = build_artifacts(tmp_path / "artifacts")
    out = tmp_path / "load.md"
    assert main(["bench", "service", "--http", "--artifacts", str(artifacts), "--clients", "2", "--seconds", "1",
                 "--lone", "2", "--places", "3", "--image-size", "640x360", "--out", str(out)]) == 0
    text = out.read_text()
    for path in ("new", "old"):
        for kind in ("image", "cloud", "descriptor"):
            lone = next(line for line in text.splitlines() if line.startswith(f"| {path} | {kind} | 2 |"))
            assert lone.count("|") == 12 and float(lone.split("|")[-2]) >= 0, lone  # the server's CPU (10 ms ticks)
            lone_cells = [c.strip() for c in lone.split("|")[1:-1]]
            if kind != "descriptor":  # the floor: bare decode and encode, and p50 against each
                decode, encode = float(lone_cells[5]), float(lone_cells[6])
                assert decode > 0 and encode > 0, lone
                p50, ratio = float(lone_cells[3]), float(lone_cells[8].rstrip("x"))
                # each cell rounded to 0.1: the ratio lies within what the rounded figures allow
                assert p50 / (decode + encode + 0.1) - 0.05 <= ratio <= p50 / max(decode + encode - 0.1, 0.05) + 0.05
            loaded = [line for line in text.splitlines() if line.startswith(f"| {path} | {kind} |")][1]
            cells = [c.strip() for c in loaded.split("|")[1:-1]]
            assert int(cells[2]) > 0 and cells[3] == "0" and float(cells[4]) > 0, loaded  # requests, no errors
            assert float(cells[-2]) > 0 and float(cells[-1]) > 0, loaded  # server and load generator CPU ms
            stages = cells[-3].split(" / ")  # parse / read / decode / encode / search / serialise
            assert len(stages) == 6 and stages[4] != "-", loaded  # every query searched
            assert (stages[3] == "-") == (kind == "descriptor"), loaded  # files are encoded, descriptors not
    assert "- image:" in text and "640 x 360 JPEG" in text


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
