"""The service reads every version of the artifact folder's manifest (docs/artifacts.md): format 1, written before
the baselines existed (the committed demo artifacts are one), is VXP's; format 2 names its method (a committed
manifest of the exporter that wrote it, tests/data/artifacts_v2); format 3 may ship image encoder variants."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from service.encoders import choose_image_encoder, load_manifest
from service.errors import ConfigError

DEMO_ARTIFACTS = Path(__file__).resolve().parents[2] / "demo" / "artifacts"
ARTIFACTS_V2 = Path(__file__).resolve().parents[1] / "data" / "artifacts_v2"


def _with_manifest(artifacts: Path, dest: Path, **changes) -> Path:
    shutil.copytree(artifacts, dest)
    manifest = json.loads((dest / "manifest.json").read_text())
    for key, value in changes.items():
        if value is None:
            manifest.pop(key, None)
        else:
            manifest[key] = value
    (dest / "manifest.json").write_text(json.dumps(manifest))
    return dest


def test_format_1_is_vxp_and_the_committed_demo_artifacts_read() -> None:
    demo = json.loads((DEMO_ARTIFACTS / "manifest.json").read_text())
    assert demo["format"] == "vxp-artifacts/1" and "method" not in demo  # the fixture of the previous version
    manifest = load_manifest(DEMO_ARTIFACTS)
    assert manifest.method == "vxp" and manifest.descriptor_dim == demo["descriptor_dim"]


def test_the_committed_format_2_manifest_reads_without_variants() -> None:
    raw = json.loads((ARTIFACTS_V2 / "manifest.json").read_text())
    assert raw["format"] == "vxp-artifacts/2" and "variants" not in raw["image_encoder"]
    manifest = load_manifest(ARTIFACTS_V2)
    assert (manifest.method, manifest.descriptor_dim, manifest.image_encoder.variants) == ("vxp", 256, {})
    assert choose_image_encoder(ARTIFACTS_V2, manifest, "auto") == ("fp32", "image_encoder.onnx")
    assert choose_image_encoder(DEMO_ARTIFACTS, load_manifest(DEMO_ARTIFACTS), "auto") == ("fp32", "image_encoder.onnx")


def test_format_2_names_its_method(artifacts: Path, tmp_path: Path) -> None:
    folder = _with_manifest(artifacts, tmp_path / "liploc", format="vxp-artifacts/2", method="liploc")
    assert load_manifest(folder).method == "liploc"


@pytest.mark.parametrize("changes, message", [
    ({"format": "vxp-artifacts/2", "method": None}, "not a valid artifact manifest"),  # 2 must name it
    ({"format": "vxp-artifacts/2", "method": "pointnetvlad"}, "method 'pointnetvlad' is not one of"),
    ({"format": "vxp-artifacts/1", "method": "liploc"}, "method 'liploc' is not one of vxp"),  # 1 is VXP's only
    ({"format": "vxp-artifacts/4"}, "expected one of vxp-artifacts/1, vxp-artifacts/2, vxp-artifacts/3"),
    ({"format": "vxp-artifacts/3", "method": "vxp", "image_encoder": {"file": "image_encoder.onnx", "input": "image",
      "output": "descriptor", "width": 32, "height": 24, "variants": {"int8-dynamic": {"file": "x.onnx"}}}},
     "not a valid artifact manifest"),  # a variant without its sha256 and speed-up
])
def test_a_manifest_that_contradicts_its_version_is_refused(artifacts: Path, tmp_path: Path, changes, message) -> None:
    folder = _with_manifest(artifacts, tmp_path / "bad", **changes)
    with pytest.raises(ConfigError, match=message):
        load_manifest(folder)
