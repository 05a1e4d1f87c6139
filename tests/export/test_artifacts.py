"""`vxp export`: the artifact folder of a trained run, its manifest, parity, and the encoders' behaviour on bad
input."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch

from export import artifacts as art
from export import cli, folder
from model.data.format import read_dataset
from model.data.loading import ImageCache, cloud_tensor
from model.errors import VxpError
from model.nets.loaders import load_cloud_network, load_image_network
from model.train.run_config import read_run_config


def test_manifest_follows_the_contract_and_the_service_accepts_it(artifacts: Path, trained: Path) -> None:
    from service.encoders import check_artifacts

    manifest = json.loads((artifacts / "manifest.json").read_text())
    assert sorted(p.name for p in artifacts.iterdir()) == ["cloud_encoder.pt", "image_encoder.onnx", "manifest.json"]
    both = (artifacts / "image_encoder.onnx").read_bytes() + (artifacts / "cloud_encoder.pt").read_bytes()
    assert manifest["model_hash"] == hashlib.sha256(both).hexdigest()
    assert manifest["source"]["config_sha256"] == hashlib.sha256((trained / "config.yaml").read_bytes()).hexdigest()
    weights = (trained / "image/model.pt").read_bytes() + (trained / "global/model.pt").read_bytes()
    assert manifest["source"]["checkpoint_sha256"] == hashlib.sha256(weights).hexdigest()
    cfg = read_run_config(trained)
    assert manifest["image_encoder"]["width"] == 64 and manifest["image_encoder"]["height"] == 48
    assert manifest["cloud_encoder"]["point_cloud_range"] == [*cfg.cloud.voxel.range_min, *cfg.cloud.voxel.range_max]
    assert manifest["camera"]["image_width"] == read_dataset(cfg.dataset).header.calibration.image_width
    assert manifest["parity"]["samples"] == 12
    assert manifest["parity"]["image_min_cosine"] >= 0.999 and manifest["parity"]["cloud_min_cosine"] >= 0.999
    assert check_artifacts(artifacts).descriptor_dim == manifest["descriptor_dim"] == 256
    assert not [p for p in artifacts.parent.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_onnx_encoder_takes_uint8_nhwc_with_dynamic_batch_and_matches_eager(artifacts: Path, trained: Path) -> None:
    net, cfg = load_image_network(trained)
    dataset = read_dataset(read_run_config(trained).dataset)
    images = ImageCache(dataset, [0, 5, 9], cfg.image_width, cfg.image_height, progress=False).images
    session = onnxruntime.InferenceSession(str(artifacts / "image_encoder.onnx"), providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].type == "tensor(uint8)" and session.get_inputs()[0].shape[1:] == [48, 64, 3]
    batch = session.run(["descriptor"], {"image": images})[0]
    single = session.run(["descriptor"], {"image": images[1:2]})[0]
    assert batch.shape == (3, 256)
    np.testing.assert_allclose(single[0], batch[1], rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        eager = net(torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0)[1].numpy()
    assert art.cosine(batch, eager).min() >= 0.999
    with pytest.raises(onnxruntime.capi.onnxruntime_pybind11_state.InvalidArgument):
        session.run(["descriptor"], {"image": np.zeros((1, 40, 64, 3), np.uint8)})  # wrong image size
    with pytest.raises(onnxruntime.capi.onnxruntime_pybind11_state.InvalidArgument):
        session.run(["descriptor"], {"image": images.astype(np.float32)})  # wrong dtype


# Runs in a fresh interpreter: loads the TorchScript encoder without `model` or `export` and feeds it bad input.
PROBE = r"""
import json, sys
import torch
enc = torch.jit.load(sys.argv[1])
cloud = torch.load(sys.argv[2])
out = {"real": enc(cloud).tolist(), "xyz": enc(cloud[:, :3]).tolist(), "float64": enc(cloud.double()).tolist()}
out["empty"] = enc(torch.zeros(0, 3)).tolist()
out["out_of_range"] = enc(torch.full((50, 4), -1000.0)).tolist()
bad = torch.cat([cloud, torch.tensor([[float("nan"), 1.0, 1.0, 0.0], [float("inf"), 0.0, 0.0, 0.0]])])
out["non_finite"] = enc(bad).tolist()
errors = {}
wrong = {"five_columns": torch.zeros(10, 5), "one_dim": torch.zeros(12), "int": torch.zeros(10, 3, dtype=torch.int64)}
for name, points in wrong.items():
    try:
        enc(points)
        errors[name] = None
    except Exception as err:
        errors[name] = str(err)
out["errors"] = errors
out["imported"] = sorted(m for m in sys.modules if m.split(".")[0] in ("model", "export", "tests"))
print(json.dumps(out))
"""


def test_cloud_encoder_loads_without_model_and_handles_bad_input(
    artifacts: Path, trained: Path, tmp_path: Path
) -> None:
    dataset = read_dataset(read_run_config(trained).dataset)
    cloud = cloud_tensor(dataset, 3)
    torch.save(cloud, tmp_path / "cloud.pt")
    probe = subprocess.run(
        [sys.executable, "-c", PROBE, str(artifacts / "cloud_encoder.pt"), str(tmp_path / "cloud.pt")],
        check=False, capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert probe.returncode == 0, probe.stderr
    out = json.loads(probe.stdout.splitlines()[-1])
    assert out["imported"] == []
    real = np.array(out["real"])
    assert real.shape == (256,) and np.isfinite(real).all()
    np.testing.assert_allclose(out["xyz"], real, rtol=0, atol=0)  # intensity is ignored
    np.testing.assert_allclose(out["float64"], real, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out["non_finite"], real, rtol=1e-6, atol=1e-6)  # NaN / inf points are dropped
    bias = load_cloud_network(trained / "global/model.pt").head.bias.detach().numpy()
    np.testing.assert_allclose(out["empty"], bias, rtol=1e-6, atol=1e-6)  # no evidence: the head's bias
    np.testing.assert_allclose(out["out_of_range"], bias, rtol=1e-6, atol=1e-6)
    assert "N x 3 or N x 4" in out["errors"]["five_columns"] and "N x 3 or N x 4" in out["errors"]["one_dim"]
    assert "float32" in out["errors"]["int"]


def test_the_cloud_encoder_has_the_same_bytes_whatever_the_interpreters_hash_seed(artifacts: Path, trained: Path,
                                                                                     tmp_path: Path) -> None:
    """TorchScript orders a module's constants by a set of names: without the fixed seed of the scripting
    interpreter, a re-export in another process would change the model hash and orphan every map it filled."""
    code = ("import sys; from pathlib import Path; from export.artifacts import export_cloud_encoder;"
            " from model.nets.loaders import load_cloud_network;"
            " export_cloud_encoder(load_cloud_network(Path(sys.argv[1])), Path(sys.argv[2]))")
    for seed in ("1", "2"):  # seeds whose set orders differ (they gave different bytes before the fix)
        out = tmp_path / seed / "cloud_encoder.pt"  # the file's name is inside it (the archive's folder)
        out.parent.mkdir()
        env = {**os.environ, "PYTHONHASHSEED": seed}
        subprocess.run([sys.executable, "-c", code, str(trained / "global/model.pt"), str(out)], env=env, check=True,
                       timeout=120, cwd=Path(__file__).resolve().parents[2])
        assert out.read_bytes() == (artifacts / "cloud_encoder.pt").read_bytes(), seed


def test_parity_failure_writes_nothing_and_names_the_sample(trained: Path, tmp_path: Path, monkeypatch) -> None:
    real_export = art.export_image_encoder

    def perturbed(network, height, width, path):
        torch.manual_seed(1)  # a freshly initialised head: what a broken export would produce
        network = type(network)(network.backbone, network.head.in_features, network.head.out_features).eval()
        real_export(network, height, width, path)

    monkeypatch.setattr(folder, "export_image_encoder", perturbed)
    out = tmp_path / "artifacts"
    with pytest.raises(VxpError, match=r"parity failed, nothing written.*"
                                       r"image encoder cosine -?\d\.\d+ < 0\.999 on sample \S+/\d+"):
        folder.export_run(trained, out, samples=4, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its staging copy


def test_parity_checks_rankings_as_well_as_cosines() -> None:
    ok = art.Parity(np.ones(3), np.full(3, 0.9995), ["a/1", "a/2", "b/1"], [])
    assert ok.failures() == [] and ok.figures()["cloud_min_cosine"] == 0.9995
    bad = art.Parity(np.array([1.0, 0.99, np.nan]), np.ones(3), ["a/1", "a/2", "b/1"], ["2D-3D query b/1"])
    assert bad.failures() == [
        "image encoder cosine 0.990000 < 0.999 on sample a/2",
        "image encoder cosine nan < 0.999 on sample b/1",
        "nearest-neighbour ranking differs from eager for 2D-3D query b/1",
    ]
    database = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    assert art.rankings(np.array([[2.9, 0.0], [0.4, 0.0]]), database, 2).tolist() == [[2, 1], [0, 1]]


def test_cli_refuses_an_existing_folder_unless_forced(artifacts: Path, trained: Path, tmp_path: Path, capsys) -> None:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "again"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    with pytest.raises(VxpError, match="already exists"):
        cli.run(parser.parse_args([str(trained), "--out", str(out), "--samples", "4", "--quiet"]))
    # --variants none: whether a variant ships is decided by this machine's speed (tests/export/test_variants.py
    # gives the bar its figures); this test is about the folder being replaced
    forced = [str(trained), "--out", str(out), "--samples", "4", "--force", "--variants", "none", "--quiet"]
    assert cli.run(parser.parse_args(forced)) == 0
    assert "image min cosine" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["cloud_encoder.pt", "image_encoder.onnx", "manifest.json"]
    # Same run, same weights: the exported encoders are byte-identical, so maps stay valid across re-exports.
    assert (json.loads((out / "manifest.json").read_text())["model_hash"]
            == json.loads((artifacts / "manifest.json").read_text())["model_hash"])
    with pytest.raises(VxpError, match="not a VXP run folder"):
        folder.export_run(tmp_path / "nothing", tmp_path / "x", progress=False)
