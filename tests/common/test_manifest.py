"""The artifact manifest's one definition (common/manifest.py): what `write_manifest` writes `read_manifest` reads
back whole; formats 1 and 2 (the committed demo artifacts and tests/data/artifacts_v2) still read; a malformed
manifest is refused with an error that names the file and the field."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from common.manifest import (
    FORMAT,
    Camera,
    CloudEncoder,
    ImageEncoder,
    ImageVariant,
    Manifest,
    ManifestError,
    read_manifest,
    write_manifest,
)

REPOSITORY = Path(__file__).resolve().parents[2]
DEMO_ARTIFACTS = REPOSITORY / "demo" / "artifacts"
ARTIFACTS_V2 = REPOSITORY / "tests" / "data" / "artifacts_v2"

MANIFEST = Manifest(
    method="liploc",
    descriptor_dim=64,
    normalized=True,
    image_encoder=ImageEncoder("image_encoder.onnx", "image", "descriptor", 32, 24,
                               {"int8-dynamic": ImageVariant("image_encoder.int8-dynamic.onnx", "ab" * 32, 1.42,
                                                             {"ms": 0.5, "fp32_ms": 0.71, "recall_change": 0.0})}),
    cloud_encoder=CloudEncoder("cloud_encoder.pt", (-50.0, -50.0, -50.0, 50.0, 50.0, 50.0),
                               {"range_image": {"rows": 16, "columns": 512, "max_range_m": 50.0}}),
    camera=Camera(320, 240, 0.6, 0.8, 0.5, 0.5, ((0, -1, 0, 0), (0, 0, -1, 0), (1, 0, 0, 0), (0, 0, 0, 1))),
    model_hash="cd" * 32,
    source={"run": "r", "config_sha256": "0" * 64, "checkpoint_sha256": "1" * 64},
    parity={"image_min_cosine": 0.99999, "cloud_min_cosine": 1.0, "samples": 16},
    variant_checks={"min_speedup": 1.3, "candidates": {"int8-dynamic": {"speedup": 1.42, "shipped": True}}},
)


def test_what_is_written_reads_back_whole(tmp_path: Path) -> None:
    written = write_manifest(tmp_path, MANIFEST)
    assert json.loads((tmp_path / "manifest.json").read_text()) == written
    assert written["format"] == FORMAT == "vxp-artifacts/3"
    assert written["cloud_encoder"]["range_image"]["rows"] == 16  # the preprocessing sits beside the file
    assert written["image_encoder"]["variants"]["int8-dynamic"]["fp32_ms"] == 0.71
    read = read_manifest(tmp_path)
    assert read.camera.lidar_to_camera[1] == (0.0, 0.0, -1.0, 0.0)
    assert read == MANIFEST


def test_the_writer_refuses_what_the_reader_would(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="method 'pointnetvlad' is not one of vxp, cattaneo, liploc"):
        write_manifest(tmp_path, Manifest(**{**MANIFEST.__dict__, "method": "pointnetvlad"}))
    assert not (tmp_path / "manifest.json").exists()


def test_format_1_is_vxp_unnormalised_without_variants() -> None:
    raw = json.loads((DEMO_ARTIFACTS / "manifest.json").read_text())
    assert raw["format"] == "vxp-artifacts/1" and "method" not in raw and "normalized" not in raw
    read = read_manifest(DEMO_ARTIFACTS)
    assert (read.format, read.method, read.normalized, read.image_encoder.variants) == ("vxp-artifacts/1", "vxp",
                                                                                        False, {})
    assert read.descriptor_dim == raw["descriptor_dim"] and read.variant_checks is None
    assert read.cloud_encoder.preprocessing["voxel_size"] == raw["cloud_encoder"]["voxel_size"]


def test_format_2_names_its_method_and_has_no_variants() -> None:
    read = read_manifest(ARTIFACTS_V2)
    assert (read.format, read.method, read.image_encoder.variants) == ("vxp-artifacts/2", "vxp", {})
    assert (read.image_encoder.width, read.image_encoder.height, read.camera.image_width) == (64, 48, 128)
    assert read.model_hash == "68f43b7a7edc3c84194788729b5ff335257e87c108f26f719469b5ef32f8e044"


def _written(tmp_path: Path, change) -> Path:
    raw = MANIFEST.to_json()
    change(raw)
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    return tmp_path


@pytest.mark.parametrize("change, message", [
    (lambda m: m.pop("descriptor_dim"), "descriptor_dim is missing"),
    (lambda m: m.update(descriptor_dim="256"), "descriptor_dim is '256', expected an integer"),
    (lambda m: m.update(format="vxp-artifacts/2", method=None), "method is None, expected a string"),
    (lambda m: m.update(format="vxp-artifacts/1"), "method 'liploc' is not one of vxp (vxp-artifacts/1)"),
    (lambda m: m.update(format="vxp-artifacts/4"), "format is 'vxp-artifacts/4', expected one of vxp-artifacts/1"),
    (lambda m: m.update(metric="cosine"), "metric 'cosine' is not supported"),
    (lambda m: m["image_encoder"].pop("height"), "image_encoder.height is missing"),
    (lambda m: m["image_encoder"]["variants"]["int8-dynamic"].pop("sha256"),
     "image_encoder.variants.int8-dynamic.sha256 is missing"),
    (lambda m: m["cloud_encoder"].update(point_cloud_range=[0, 0, 0]),
     "cloud_encoder.point_cloud_range is [0, 0, 0], expected a list of 6 numbers"),
    (lambda m: m["camera"].update(lidar_to_camera=[[1, 0], [0, 1]]), "camera.lidar_to_camera is"),
    (lambda m: m["camera"].update(fx="wide"), "camera.fx is 'wide', expected a number"),
])
def test_a_malformed_manifest_is_refused_naming_its_field(tmp_path: Path, change, message) -> None:
    folder = _written(tmp_path, change)
    expected = f"{tmp_path / 'manifest.json'} is not a valid artifact manifest: {message}"
    with pytest.raises(ManifestError, match=re.escape(expected)):
        read_manifest(folder)


def test_a_manifest_that_is_no_json_object_is_refused(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text("[1, 2]")
    with pytest.raises(ManifestError, match=r"not a valid artifact manifest: the manifest is \[1, 2\], expected an"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ManifestError, match="not a valid artifact manifest: Expecting property name"):
        read_manifest(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_manifest(tmp_path / "nowhere")
