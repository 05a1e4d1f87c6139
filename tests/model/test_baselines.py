"""The paper's baselines (issue 22), Cattaneo et al. and LIP-Loc, trained, evaluated, exported and served the way VXP
is, on the tiny synthetic town: `vxp train all` runs each method's own stages, `vxp eval` reads their run folders
as any other, and `vxp export` writes artifacts that name the method and that the service loads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.data.format import read_dataset
from model.data.loading import cloud_tensor
from service.encoders import Encoders
from tests.conftest import TINY
from vxp.cli import main

# The tiny run's image network (so the Cattaneo teacher is the VXP run's, as in the CPU study) and tiny students
TINY_IMAGE = [o for o in TINY if o.startswith(("image.", "train_image."))]
TINY_CATTANEO = [*TINY_IMAGE, ("cattaneo.network={vfe_channels: [8, 16], conv_input: 8, encoder1: [8], encoder2: [8],"
                 " encoder3: [16], out_channels: 16}"), "cattaneo.voxel.voxel_size=[1.5, 1.5, 1.5]",
                 "cattaneo.voxel.max_voxels=3000", "cattaneo.front_channels=16", "cattaneo.aspp_channels=16",
                 "cattaneo.clusters=8", "train_global.epochs=1", "train_global.batch_size=8"]
TINY_LIPLOC = [*TINY_IMAGE, ("liploc.range_image={rows: 16, columns: 512, fov_up_deg: 16.0, fov_down_deg: -16.0,"
               " max_range_m: 50.0, crop_rows: 16, crop_azimuth_deg: 120.0}"),
               "liploc.encoder.image_height=32", "liploc.encoder.image_width=96", "train_liploc.epochs=1",
               "train_liploc.batch_size=8"]


def _train(run: Path, town: Path, preset: str, overrides: list[str], *extra: str) -> None:
    sets = [arg for o in overrides for arg in ("--set", o)]
    assert main(["train", "all", "--run", str(run), "--dataset", str(town), "--preset", preset, *sets, *extra,
                 "--quiet"]) == 0


def _evaluate_and_export(run: Path, tmp_path: Path) -> tuple[dict, dict]:
    assert main(["eval", str(run), "--quiet"]) == 0
    results = json.loads((run / "eval" / "results.json").read_text())["modes"]
    # --variants none: a variant ships or not by this machine's speed, which is not what these tests are about
    assert main(["export", str(run), "--out", str(tmp_path / "artifacts"), "--samples", "4", "--variants", "none",
                 "--quiet"]) == 0
    return results, json.loads((tmp_path / "artifacts" / "manifest.json").read_text())


def test_cattaneo_trains_its_student_on_the_vxp_runs_teacher(town: Path, trained: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "cattaneo"
    _train(run, town, "cattaneo-cpu", TINY_CATTANEO, "--image-from", str(trained))
    out = capsys.readouterr().out
    assert out.count("stage ") == 2 and "stage global" in out and "stage local" not in out  # its two stages
    assert (run / "image" / "model.pt").read_bytes() == (trained / "image" / "model.pt").read_bytes()
    results, manifest = _evaluate_and_export(run, tmp_path)
    assert set(results) == {"2D-3D", "3D-2D", "2D-2D", "3D-3D"} and results["2D-3D"]["mean"]["num_evaluated"] > 0
    assert manifest["format"] == "vxp-artifacts/3" and manifest["method"] == "cattaneo"
    assert manifest["cloud_encoder"]["voxel_size"] == [1.5, 1.5, 1.5] and "projection" not in manifest["cloud_encoder"]
    encoders = Encoders(tmp_path / "artifacts", threads=1)
    descriptor, _ = encoders.encode_cloud(cloud_tensor(read_dataset(town), 0).numpy())
    assert descriptor.shape == (256,) and np.isfinite(descriptor).all()
    # a stage the method does not have is refused by name
    assert main(["train", "local", "--run", str(run), "--quiet"]) != 0
    assert "method cattaneo has no local stage (its stages: image, global)" in capsys.readouterr().err


def test_liploc_trains_both_encoders_in_one_stage(town: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "liploc"
    _train(run, town, "liploc-cpu", TINY_LIPLOC)
    assert capsys.readouterr().out.count("stage ") == 1
    for written in ("image/model.pt", "global/model.pt", "liploc/losses.csv", "liploc/summary.json"):
        assert (run / written).is_file(), written
    results, manifest = _evaluate_and_export(run, tmp_path)
    assert results["3D-2D"]["mean"]["num_evaluated"] > 0
    assert manifest["method"] == "liploc" and manifest["normalized"] is True
    assert manifest["cloud_encoder"]["range_image"]["rows"] == 16
    assert manifest["cloud_encoder"]["point_cloud_range"] == [-50.0, -50.0, -50.0, 50.0, 50.0, 50.0]
    encoders = Encoders(tmp_path / "artifacts", threads=1)
    descriptor, _ = encoders.encode_cloud(cloud_tensor(read_dataset(town), 0).numpy())
    assert float(np.linalg.norm(descriptor)) == pytest.approx(1.0, abs=1e-4)  # LIP-Loc retrieves by cosine


def test_a_baseline_preset_that_contradicts_its_method_is_refused(town: Path, tmp_path: Path, capsys) -> None:
    assert main(["train", "all", "--run", str(tmp_path / "bad"), "--dataset", str(town), "--preset", "cattaneo-cpu",
                 "--set", "train_global.init=local", "--quiet"]) != 0
    assert "method cattaneo trains its student from scratch" in capsys.readouterr().err
