"""What `vxp export` prints: its errors once prefixed, and each figure of a variant once, at one rounding (the
manifest's)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from export import cli as export_cli
from export.variants import VariantCheck, variant_file, variants_entry
from model.train.run_config import new_run_config, save_run_config
from vxp.cli import main


def test_an_error_is_prefixed_once(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    save_run_config(run, new_run_config(tmp_path, "cpu"))  # no stage trained
    assert main(["export", str(run), "--out", str(tmp_path / "artifacts"), "--threads", "0"]) == 2
    assert capsys.readouterr().err == "vxp export: error: --threads must be at least 1, got 0\n"
    assert main(["export", str(run), "--out", str(tmp_path / "artifacts")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vxp export: error: ") and err.count("export:") == 1 and "is missing" in err


def test_a_variants_figures_are_printed_as_the_manifest_records_them(tmp_path: Path, capsys, monkeypatch) -> None:
    # R@1 changes by 19.0496 points: rounded to 19.05 in the manifest; 19.1 and 19.0 when printed at 0.1 from each
    recall = {"2D-3D": (50.0, 30.9504), "3D-2D": (40.0, 40.0), "2D-2D": (90.0, 90.0)}
    check = VariantCheck("int8-static", fp32_ms=3.0, ms=2.0, min_cosine=0.99, recall_at_1=recall)
    (tmp_path / variant_file(check.name)).write_bytes(b"refused: deleted")
    _, checks = variants_entry(tmp_path, [check], {"2D-3D": 26, "3D-2D": 26, "2D-2D": 26}, 1.3, 0.5, 2, 1000)
    manifest = {"model_hash": "0" * 64, "variant_checks": checks,
                "parity": {"samples": 4, "image_min_cosine": 1.0, "cloud_min_cosine": 1.0, "rankings": "identical"}}
    monkeypatch.setattr(export_cli, "export_run", lambda *args, **kwargs: json.loads(json.dumps(manifest)))
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "artifacts"), "--quiet"]) == 0
    line = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("image encoder int8-static"))
    assert checks["candidates"]["int8-static"]["recall_change"] == pytest.approx(19.05)
    assert re.findall(r"([\d.]+) points", line) == ["19.05", "19.05"], line
    assert line.endswith("not shipped: R@1 changes by 19.05 points (> 0.5)")
