"""Run folders written before the package layout changed still work: tests/data/old_run/config.yaml is the tiny
run's config.yaml as the earlier code wrote it (commit 188476d; `image.pretrained` null), and the run's folder may
hold the flat descriptor cache of that code (RUN/eval/descriptors/RUN.MODALITY.HASH.npy)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from model.config import save_config
from model.train.run_config import read_run_config
from tests.paths import OLD_RUN_CONFIG
from vxp.cli import main


def _old_run(trained: Path, town: Path, dest: Path) -> Path:
    """The trained tiny run (same networks as the old config describes) with the old config.yaml and cache."""
    shutil.copytree(trained, dest, ignore=shutil.ignore_patterns("eval"))
    text = OLD_RUN_CONFIG.read_text().replace("dataset: /tmp/x-dataset", f"dataset: {town.resolve()}")
    (dest / "config.yaml").write_text(text)
    stale = dest / "eval" / "descriptors"
    stale.mkdir(parents=True)
    np.save(stale / "run00.image.0123456789abcdef.npy", np.zeros((3, 256), np.float32))  # never read any more
    return dest


# Settings added since, each with the default that keeps an old run's behaviour: (section, line written).
ADDED = {("train_image", "precision: fp32"), ("train_local", "sparse_backend: torch"),
         ("train_global", "sparse_backend: torch"), ("train_local", "augment:"), ("train_local", "point_dropout: 0.0"),
         ("train_local", "intensity_scale: 0.0"), ("train_global", "contrast: 0.0"),
         ("train_global", "contrast_temperature: 1.0"), ("image", "pool: gem"), ("image", "head: linear"),
         ("image", "head_dropout: 0.1"), ("image", "normalize: false"),
         # the method and the baselines' sections (issue 22): an old run is VXP's
         ("method: vxp", "method: vxp"), ("cattaneo: null", "cattaneo: null"), ("liploc: null", "liploc: null"),
         ("train_liploc: null", "train_liploc: null")}


def _lines_by_section(text: str) -> set[tuple[str, str]]:
    section, out = "", set()
    for line in text.splitlines():
        section = line.rstrip(":") if not line.startswith(" ") else section
        out.add((section, line.strip()))
    return out


def test_an_old_config_reads_and_writes_back_with_only_the_new_defaults_added(tmp_path: Path) -> None:
    cfg = read_run_config(OLD_RUN_CONFIG.parent)
    assert cfg.train_image.lr == 1e-4 and cfg.train_global.head == "least_squares" and cfg.cloud.feature_map == (3, 4)
    assert cfg.train_image.precision == "fp32" and cfg.train_local.sparse_backend == "torch"
    save_config(cfg, tmp_path / "config.yaml")
    old, new = _lines_by_section(OLD_RUN_CONFIG.read_text()), _lines_by_section((tmp_path / "config.yaml").read_text())
    assert old <= new and new - old == ADDED


def test_an_old_run_resumes_evaluates_and_exports(trained: Path, town: Path, tmp_path: Path, capsys) -> None:
    run = _old_run(trained, town, tmp_path / "old")
    assert main(["train", "all", "--run", str(run), "--quiet"]) == 0  # every stage finished: nothing to train
    assert capsys.readouterr().out.count("model.pt") == 3
    assert main(["eval", str(run), "--modes", "2D-3D", "--quiet"]) == 0
    figures = json.loads((run / "eval" / "results.json").read_text())["modes"]["2D-3D"]
    assert figures["mean"]["num_evaluated"] > 0
    # --variants none: a variant ships or not by this machine's speed, which is not what this test is about
    assert main(["export", str(run), "--out", str(tmp_path / "artifacts"), "--samples", "4", "--variants", "none",
                 "--quiet"]) == 0
    manifest = json.loads((tmp_path / "artifacts" / "manifest.json").read_text())
    assert manifest["format"] == "vxp-artifacts/3" and manifest["cloud_encoder"]["voxel_size"] == [0.8, 0.8, 0.4]
    assert manifest["method"] == "vxp"  # an old run is VXP's
