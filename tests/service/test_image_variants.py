"""A faster image encoder shipped in the artifact folder (format 3, docs/artifacts.md): VXP_IMAGE_ENCODER picks fp32,
a shipped variant, or auto (the variant measured fastest at export); the file must match its recorded sha256, and
/v1/ready names the encoder loaded. The variants here are the tiny image network with other weights, so that which
file was loaded shows in the descriptors."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch
from PIL import Image

from service.encoders import Encoders
from service.errors import ConfigError
from tests.service.conftest import IMAGE_SIZE, TinyImageNet, png_bytes, wait_ready


def _variant(folder: Path, name: str, seed: int) -> dict[str, object]:
    """Write image_encoder.NAME.onnx (the tiny network with weights of `seed`); its manifest entry."""
    torch.manual_seed(seed)
    width, height = IMAGE_SIZE
    path = folder / f"image_encoder.{name}.onnx"
    torch.onnx.export(TinyImageNet().eval(), (torch.zeros(1, height, width, 3, dtype=torch.uint8),), str(path),
                      input_names=["image"], output_names=["descriptor"],
                      dynamic_axes={"image": {0: "batch"}, "descriptor": {0: "batch"}}, opset_version=17, dynamo=False)
    return {"file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


@pytest.fixture(scope="module")
def with_variants(artifacts: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny artifacts as format 3 with two variants: `slow` (1.4x) and `fast` (2.0x)."""
    folder = tmp_path_factory.mktemp("variants") / "artifacts"
    shutil.copytree(artifacts, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["format"] = "vxp-artifacts/3"
    manifest["method"] = "vxp"
    manifest["image_encoder"]["variants"] = {"slow": {**_variant(folder, "slow", 1), "speedup": 1.4},
                                             "fast": {**_variant(folder, "fast", 2), "speedup": 2.0}}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def _descriptor_of(path: Path, image: np.ndarray) -> np.ndarray:
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["descriptor"], {"image": image[None]})[0][0]


@pytest.mark.parametrize(("wanted", "loaded", "file"), [
    ("auto", "fast", "image_encoder.fast.onnx"),  # the largest measured speed-up
    ("fp32", "fp32", "image_encoder.onnx"),
    ("slow", "slow", "image_encoder.slow.onnx"),
])
def test_the_setting_picks_the_image_encoder(with_variants: Path, wanted: str, loaded: str, file: str) -> None:
    width, height = IMAGE_SIZE
    image = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    encoders = Encoders(with_variants, threads=1, image_encoder=wanted)
    try:
        assert encoders.image_encoder == loaded
        descriptor, _ = encoders.encode_image(image)
    finally:
        encoders.close()
    np.testing.assert_allclose(descriptor, _descriptor_of(with_variants / file, image), rtol=1e-5, atol=1e-6)
    others = {"image_encoder.onnx", "image_encoder.fast.onnx", "image_encoder.slow.onnx"} - {file}
    for other in others:  # the three networks differ, so the descriptor says which one ran
        assert not np.allclose(descriptor, _descriptor_of(with_variants / other, image), atol=1e-3)


def test_auto_is_fp32_without_variants(artifacts: Path) -> None:
    encoders = Encoders(artifacts, threads=1)
    try:
        assert encoders.image_encoder == "fp32"
    finally:
        encoders.close()


def test_an_unknown_variant_is_refused_naming_the_choices(with_variants: Path) -> None:
    with pytest.raises(ConfigError, match=r"VXP_IMAGE_ENCODER=int8-static: .* ships no such image encoder; choose from"
                                          r" auto, fp32, slow, fast"):
        Encoders(with_variants, threads=1, image_encoder="int8-static")


def test_a_modified_variant_is_refused(with_variants: Path, tmp_path: Path) -> None:
    copy = tmp_path / "artifacts"
    shutil.copytree(with_variants, copy)
    with open(copy / "image_encoder.fast.onnx", "ab") as handle:
        handle.write(b"tampered")
    with pytest.raises(ConfigError, match=r"image_encoder\.fast\.onnx: its sha256 is .* modified after export"):
        Encoders(copy, threads=1)
    (copy / "image_encoder.fast.onnx").unlink()
    with pytest.raises(ConfigError, match=r"image_encoder\.fast\.onnx does not exist"):
        Encoders(copy, threads=1)
    Encoders(copy, threads=1, image_encoder="slow").close()  # the others still load


def test_ready_names_the_loaded_encoder_and_queries_use_it(with_variants: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    monkeypatch.setenv("VXP_ARTIFACTS", str(with_variants))
    monkeypatch.setenv("VXP_STORE", str(tmp_path / "store"))
    monkeypatch.setenv("VXP_THREADS", "1")
    monkeypatch.setenv("VXP_IMAGE_ENCODER", "slow")
    with TestClient(create_app(Settings.from_env())) as client:
        wait_ready(client)
        ready = client.get("/v1/ready").json()
        assert ready["image_encoder"] == "slow"
        # a variant is the same model: maps it fills carry the fp32 model hash
        assert ready["model_hash"] == json.loads((with_variants / "manifest.json").read_text())["model_hash"]
        png = png_bytes(3, IMAGE_SIZE)  # the encoder's input size and aspect: fitted unchanged
        encoded = client.post("/v1/encode", files={"file": ("a.png", png)})
        assert encoded.status_code == 200, encoded.text
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    np.testing.assert_allclose(encoded.json()["descriptor"],
                               _descriptor_of(with_variants / "image_encoder.slow.onnx", pixels), rtol=1e-5, atol=1e-5)


def test_vxp_serve_refuses_an_unknown_variant_in_one_line(with_variants: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "service", "--artifacts", str(with_variants), "--store",
                             str(tmp_path / "store"), "--image-encoder", "turbo"],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "VXP_IMAGE_ENCODER=turbo" in result.stderr
