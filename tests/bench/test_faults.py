"""`vxp bench faults`: its inputs, its scenario selection and its report from given figures, and one cheap scenario
against a real server (no assertion on a measured time)."""

from __future__ import annotations

import argparse
import tarfile
from pathlib import Path

import numpy as np
import pytest

from common.report import NOTES_BEGIN, NOTES_END
from service.errors import ServiceError
from service.formats import Limits, decode
from tests.service.conftest import build_artifacts
from vxp.bench import faults
from vxp.cli import main

MIB = 1 << 20
FIGURES: dict[str, dict] = {
    "headers": {"header_bytes": 64 * MIB, "answer": "HTTP/1.1 431 Request Header Fields Too Large", "seconds": 0.35,
                "rss_before": 297 * MIB, "rss_peak": 298 * MIB, "rss_after": 297 * MIB, "limit": 65536},
    "las": {"bytes": 3627, "requests": 20, "rss_before": 307 * MIB, "rss_after": 308 * MIB, "message": "bomb.las: no",
            "paths": [{"path": "/v1/encode", "admin": False, "answers": "422 x 20", "median_ms": 1.1, "max_ms": 2.2},
                      {"path": "/v1/maps/m/places", "admin": True, "answers": "422 x 20", "median_ms": 1.5,
                       "max_ms": 5.9}]},
    "deadline": {"bytes": 30_000_000, "points": 800_000, "rows": [
        {"decode_seconds": 2.0, "status": 422, "seconds": 2.3, "message": "took longer than 2 s",
         "rss_before": 312 * MIB, "rss_after": 345 * MIB, "tree_before": 400 * MIB, "tree_peak": 873 * MIB,
         "tree_after": 450 * MIB, "next": 200}]},
    "png8": {"bytes": 47630, "budget": 2048 * MIB, "rows": [
        {"workers": 2, "answers": "200 x 3, 503 x 5", "retry_after": True, "seconds": 6.4, "baseline": 344 * MIB,
         "peak": 391 * MIB, "after": 347 * MIB, "tree_baseline": 390 * MIB, "tree_peak": 1500 * MIB},
        {"workers": 0, "answers": "200 x 8", "retry_after": True, "seconds": 18.0, "baseline": 344 * MIB,
         "peak": 4181 * MIB, "after": 2771 * MIB, "tree_baseline": 344 * MIB, "tree_peak": 4181 * MIB}]},
    "overhead": {"settings": [2, 0], "requests": 200, "rows": [
        {"input": "1242 x 375 PNG", "bytes": 1, "median_ms": {"2": 22.07, "0": 20.04}}]},
    "bomb": {"bytes": 2087443, "member": 2048 * MIB, "status": 413, "seconds": 0.01, "message": "an archive bomb"},
    "integrity": {"descriptors_plain": 0.56, "descriptors_verified": 0.95, "damaged_places": 0.93, "rebuild": 1.3,
                  "load_plain": 0.32, "sha256": 0.09, "load_verified": 1.46, "places": 100_000, "dim": 256,
                  "index_bytes": 103_000_000},
}


def options(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    faults.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_every_scenario_runs_by_default_and_each_alone() -> None:
    assert options().scenarios == list(faults.SCENARIOS) == list(FIGURES)
    assert options("--scenarios", "bomb", "las").scenarios == ["bomb", "las"]
    with pytest.raises(SystemExit):
        options("--scenarios", "disk-full")  # a test, not a scenario


def test_the_vlr_bomb_announces_four_billion_vlrs_and_is_refused_by_its_size() -> None:
    data = faults.vlr_bomb()
    assert data[:4] == b"LASF" and int.from_bytes(data[100:104], "little") == 0xFFFFFFFF and len(data) < 4096
    with pytest.raises(ServiceError, match="announces 4294967295 VLRs") as refused:
        decode(data, Limits(2_000_000, 50_000_000), "bomb.las")
    assert refused.value.status == 422


def test_the_slow_ply_is_legal() -> None:
    decoded = decode(faults.ascii_ply(1000), Limits(2_000_000, 50_000_000), "slow.ply")
    assert decoded.array.shape == (1000, 4) and np.isfinite(decoded.array).all()


def test_the_gzip_bomb_holds_a_manifest_and_a_member_a_thousand_times_its_size(tmp_path: Path) -> None:
    path = faults.gzip_bomb(tmp_path / "bomb.tar.gz", 64 * MIB)
    with tarfile.open(path) as archive:
        members = [(m.name, m.size) for m in archive.getmembers()]
    assert members[0][0] == "places.csv" and members[1] == ("zeros.npy", 64 * MIB)
    assert path.stat().st_size < 64 * MIB / 500


def test_answers_and_the_memory_of_a_process_tree() -> None:
    assert faults.answers([503, 200, 503, 200, 200]) == "200 x 3, 503 x 2"
    import os

    own = faults.memory(os.getpid())
    assert 0 < own["VmRSS"] <= own["VmHWM"]
    with faults.sampled_peak(os.getpid()) as peak:
        pass
    assert peak[0] >= faults.tree_rss(os.getpid()) // 2 > 0


def test_the_report_has_a_section_per_scenario_with_its_figures() -> None:
    text = "\n".join(faults.report(FIGURES, ["Written by `vxp bench faults` on a day."]))
    assert text.startswith("# Service faults") and "Written by `vxp bench faults` on a day." in text
    for title in ("## A 64 MiB request header", "## A LAS announcing 0xFFFFFFFF VLRs",
                  "## A legal upload slower than the decode deadline", "## 8 concurrent 7000 x 7000 PNGs",
                  "## What decoding in a worker costs a request", "## A gzip bomb to places/bulk", "## Integrity"):
        assert title in text
    assert "| HTTP/1.1 431 Request Header Fields Too Large | 297 MiB | 298 MiB | 297 MiB | 0.35 s |" in text
    assert "| `POST /v1/maps/m/places` (admin) | 422 x 20 | 1.5 ms | 5.9 ms |" in text
    assert "307 MiB before the 40 requests, 308 MiB after: +1.0 MiB" in text
    assert "| 2 | 422 | 2.30 s | 312 MiB | 345 MiB | 400 MiB | 873 MiB | 450 MiB | 200 |" in text
    assert "| 0 | 200 x 8 | yes | 18.00 s | 344 MiB | 4,181 MiB | 2,771 MiB | 344 MiB | 4,181 MiB |" in text
    assert "| 1242 x 375 PNG | 22.07 ms | 20.04 ms | +2.03 ms |" in text
    assert "| 413 | 0.01 s |" in text and "SHA-256 of the 103 MB index file | 0.09 |" in text
    assert "## Integrity" not in "\n".join(faults.report({"bomb": FIGURES["bomb"]}, []))


def test_a_run_writes_the_chosen_scenarios_and_keeps_the_notes(tmp_path: Path, monkeypatch) -> None:
    ran = []
    for name in faults.SCENARIOS:
        monkeypatch.setitem(faults.SCENARIOS, name, lambda args, name=name: ran.append(name) or FIGURES[name])
    out = tmp_path / "faults.md"
    out.write_text(f"# old\n\n{NOTES_BEGIN}\nThe analysis.\n{NOTES_END}\n")
    artifacts = build_artifacts(tmp_path / "artifacts")
    assert main(["bench", "faults", "--artifacts", str(artifacts), "--scenarios", "bomb", "las", "--out",
                 str(out)]) == 0
    text = out.read_text()
    assert ran == ["bomb", "las"]
    assert "--scenarios bomb las" in text and "Machine: " in text
    assert text.index("## A gzip bomb") < text.index("## A LAS") < text.index("The analysis.")
    assert "## Integrity" not in text and "# old" not in text


@pytest.mark.slow
def test_the_las_scenario_against_a_real_server_is_refused_every_time(tmp_path: Path) -> None:
    figures = faults.las(options("--artifacts", str(build_artifacts(tmp_path / "artifacts")), "--requests", "2"))
    assert [p["answers"] for p in figures["paths"]] == ["422 x 2"] * 3
    assert "announces 4294967295 VLRs" in figures["message"]
