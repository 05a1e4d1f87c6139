"""Fixtures for the service tests: an artifact folder exported from tiny untrained networks, and a test client.

The networks are defined here, not imported from `model`, so the service is tested against the artifact contract
(docs/artifacts.md) alone: an ONNX image encoder (uint8 NHWC, normalisation in the graph, dynamic batch) and a
TorchScript cloud encoder (N x 3|4 float32 -> [D]).
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

DIM = 16
IMAGE_SIZE = (32, 24)  # width, height of the tiny image encoder
POINT_CLOUD_RANGE = [0.0, -22.0, -4.0, 44.0, 22.0, 18.0]
ADMIN = "admin-secret"
READER = "reader-secret"


class TinyImageNet(torch.nn.Module):
    """uint8 [N, H, W, 3] -> float32 [N, D]; ImageNet normalisation inside the graph, as the contract asks."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        self.conv = torch.nn.Conv2d(3, 8, kernel_size=4, stride=4)
        self.head = torch.nn.Linear(8 * 4, DIM)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.permute(0, 3, 1, 2).float() / 255.0
        x = (x - self.mean) / self.std
        x = torch.relu(self.conv(x))
        x = torch.nn.functional.adaptive_avg_pool2d(x, (2, 2)).flatten(1)
        return self.head(x)


class TinyCloudNet(torch.nn.Module):
    """float32 [N, 3|4] -> float32 [D]: range crop, a shared point MLP and max pooling (a PointNet in miniature)."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("low", torch.tensor(POINT_CLOUD_RANGE[:3]))
        self.register_buffer("high", torch.tensor(POINT_CLOUD_RANGE[3:]))
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.ReLU(), torch.nn.Linear(32, DIM))
        self.dim = DIM

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz = points[:, :3]
        inside = ((xyz >= self.low) & (xyz < self.high)).all(dim=1)
        xyz = xyz[inside]
        if xyz.shape[0] == 0:
            return torch.zeros(self.dim)
        return self.mlp(xyz / self.high).max(dim=0).values


def build_artifacts(out: Path) -> Path:
    """Write image_encoder.onnx, cloud_encoder.pt and manifest.json for the tiny networks into `out`."""
    torch.manual_seed(0)
    out.mkdir(parents=True, exist_ok=True)
    width, height = IMAGE_SIZE
    image_net = TinyImageNet().eval()
    torch.onnx.export(
        image_net,
        (torch.zeros(1, height, width, 3, dtype=torch.uint8),),
        str(out / "image_encoder.onnx"),
        input_names=["image"],
        output_names=["descriptor"],
        dynamic_axes={"image": {0: "batch"}, "descriptor": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )
    torch.jit.script(TinyCloudNet().eval()).save(str(out / "cloud_encoder.pt"))
    digest = hashlib.sha256()
    for name in ("image_encoder.onnx", "cloud_encoder.pt"):
        digest.update((out / name).read_bytes())
    manifest = {
        "format": "vxp-artifacts/1",
        "descriptor_dim": DIM,
        "metric": "l2",
        "image_encoder": {"file": "image_encoder.onnx", "input": "image", "output": "descriptor",
                          "width": width, "height": height},
        "cloud_encoder": {"file": "cloud_encoder.pt", "point_cloud_range": POINT_CLOUD_RANGE,
                          "voxel_size": [0.4, 0.4, 0.2], "max_points_per_voxel": 35, "max_voxels": 10000},
        "camera": {"image_width": 320, "image_height": 240, "fx": 0.6, "fy": 0.8, "cx": 0.5, "cy": 0.5,
                   "lidar_to_camera": [[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]]},
        "model_hash": digest.hexdigest(),
        "source": {"run": "tiny-untrained-test-networks", "config_sha256": "0" * 64, "checkpoint_sha256": "0" * 64},
        "parity": {"image_min_cosine": 1.0, "cloud_min_cosine": 1.0, "samples": 0},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out


@pytest.fixture(scope="session")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_artifacts(tmp_path_factory.mktemp("artifacts"))


def png_bytes(seed: int, size: tuple[int, int] = (40, 30)) -> bytes:
    """A random RGB PNG (width, height); different seeds give different images."""
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    return buffer.getvalue()


def cloud_array(seed: int, n: int = 200) -> np.ndarray:
    """A random N x 4 float32 cloud inside the encoder's range."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([1, -20, -3], [40, 20, 10], size=(n, 3))
    intensity = rng.uniform(0, 1, size=(n, 1))
    return np.hstack([xyz, intensity]).astype(np.float32)


def npy_bytes(seed: int, n: int = 200) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, cloud_array(seed, n))
    return buffer.getvalue()


def admin() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN}"}


@pytest.fixture
def make_client(artifacts: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A factory for in-process clients over a fresh store; keyword arguments become VXP_* environment settings."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    clients: list[TestClient] = []

    def factory(**env: str) -> TestClient:
        monkeypatch.setenv("VXP_ARTIFACTS", str(artifacts))
        monkeypatch.setenv("VXP_STORE", str(tmp_path / "store"))
        monkeypatch.setenv("VXP_ADMIN_TOKEN", ADMIN)
        monkeypatch.setenv("VXP_THREADS", "1")
        for key, value in env.items():
            if value is None:
                monkeypatch.delenv(f"VXP_{key.upper()}", raising=False)
            else:
                monkeypatch.setenv(f"VXP_{key.upper()}", value)
        client = TestClient(create_app(Settings.from_env()), raise_server_exceptions=False)
        client.__enter__()
        clients.append(client)
        wait_ready(client)
        return client

    yield factory
    for client in clients:
        client.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> Iterator:
    return make_client()


def wait_ready(client, timeout: float = 30.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while client.get("/v1/ready").status_code != 200:
        if time.monotonic() > deadline:
            raise AssertionError("service did not become ready")
        time.sleep(0.02)
