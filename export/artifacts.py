"""The two encoders of the artifact folder (docs/artifacts.md) and their parity with the eager networks.

    image_encoder.onnx   the image network behind a uint8 NHWC input (ImageEncoder), ONNX opset 17
    cloud_encoder.pt     the cloud network behind one N x 3 | N x 4 cloud (CloudEncoder), torch.jit.script
Every method (VXP and the baselines, model/train/run_config.py) is exported alike: its run holds the image
network in image/model.pt and the cloud network in global/model.pt, and the cloud checkpoint names its kind.

Parity is measured on real samples of the run's dataset, with the exported files as the service will load them:
every checked sample must reach cosine >= MIN_COSINE between exported and eager descriptors, and the top-k
nearest-neighbour rankings of a small retrieval (all four modes among the checked samples) must be identical.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from model.data.format import PlaceDataset
from model.data.loading import ImageCache, cloud_tensor
from model.data.subsample import evenly
from model.errors import VxpError
from model.nets.image_network import ImageNetwork, ImageNetworkConfig

IMAGE_FILE, CLOUD_FILE = "image_encoder.onnx", "cloud_encoder.pt"
IMAGE_INPUT, IMAGE_OUTPUT = "image", "descriptor"
OPSET = 17
MIN_COSINE = 0.999
RANK_DEPTH = 5  # top-k compared in the parity retrieval


class ImageEncoder(nn.Module):
    """uint8 RGB N x H x W x 3 -> descriptor N x D: what image_encoder.onnx computes (normalisation inside)."""

    def __init__(self, network: ImageNetwork):
        super().__init__()
        self.network = network

    def forward(self, image: Tensor) -> Tensor:
        rgb = image.permute(0, 3, 1, 2).to(torch.float32) / 255.0  # the [0, 1] input ImageNetwork normalises
        return self.network(rgb)[1]


class CloudEncoder(nn.Module):
    """One LiDAR cloud float N x 3 | N x 4 -> descriptor [D]: what cloud_encoder.pt computes.

    Bad shapes and non-float dtypes raise ValueError (a builtin, so a process that never imported `model` gets
    it as a plain torch.jit.Error with this message); non-finite and out-of-range points are dropped by the
    voxeliser, and a cloud with no voxel left inside the image gets the head's bias (CloudNetwork's rule). The
    baselines' cloud networks take the same input (model/nets/cattaneo_network.py, liploc_network.py).
    """

    def __init__(self, network: nn.Module):
        super().__init__()
        self.network = network

    def forward(self, points: Tensor) -> Tensor:
        if points.dim() != 2 or (points.size(1) != 3 and points.size(1) != 4):
            raise ValueError("cloud encoder: points must be N x 3 or N x 4 (x, y, z[, intensity]), got shape "
                             + str(points.shape))
        if not points.is_floating_point():
            raise ValueError("cloud encoder: points must be float32, got " + str(points.dtype))
        return self.network(points.to(torch.float32))[0]


def export_image_encoder(network: ImageNetwork, height: int, width: int, path: Path) -> None:
    """ONNX export with a dynamic batch axis at the fixed training resolution."""
    # The legacy exporter (onnxscript, which dynamo needs, is not installed) puts children back in training mode
    # unless the wrapper itself is in eval mode, which would export BatchNorm with batch statistics.
    encoder = ImageEncoder(network).eval()
    with torch.no_grad(), warnings.catch_warnings():
        # The traced shape checks are constant at the fixed resolution, which is what the export means.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            encoder,
            (torch.zeros(2, height, width, 3, dtype=torch.uint8),),
            str(path),
            input_names=[IMAGE_INPUT],
            output_names=[IMAGE_OUTPUT],
            dynamic_axes={IMAGE_INPUT: {0: "batch"}, IMAGE_OUTPUT: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )


# TorchScript writes a module's constants in the iteration order of a Python set of their names, so the file's
# bytes, and with them the model hash that maps record, would change with each interpreter's string-hash seed. The
# cloud encoder is therefore scripted in a fresh interpreter with this seed: one run exports the same bytes always.
SCRIPT_HASH_SEED = "0"
_SCRIPT_CHILD = (
    "import sys, torch; from pathlib import Path; from export.artifacts import export_cloud_encoder;"
    " export_cloud_encoder(torch.load(sys.argv[1], weights_only=False), Path(sys.argv[2]))"
)


def export_cloud_encoder(network: nn.Module, path: Path) -> None:
    """torch.jit.script of CloudEncoder(network), byte for byte the same for the same weights (SCRIPT_HASH_SEED)."""
    if os.environ.get("PYTHONHASHSEED") == SCRIPT_HASH_SEED:
        torch.jit.script(CloudEncoder(network).eval()).save(str(path))
        return
    with tempfile.TemporaryDirectory() as tmp:
        pickled = Path(tmp) / "network.pt"
        torch.save(network, pickled)
        env = {**os.environ, "PYTHONHASHSEED": SCRIPT_HASH_SEED,
               "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        child = subprocess.run([sys.executable, "-c", _SCRIPT_CHILD, str(pickled), str(path)], env=env,
                               capture_output=True, text=True, check=False)
    if child.returncode != 0:
        last = (child.stderr.strip().splitlines() or ["no output"])[-1]
        raise VxpError(f"scripting the cloud encoder failed: {last}")


def onnx_session(path: Path, threads: int = 0, optimization: str = "all", spinning: bool = True):
    """An onnxruntime CPU session (threads 0 = onnxruntime's default; `spinning` False: idle intra-op threads
    sleep, as the service's do)."""
    import onnxruntime

    levels = {
        "disabled": onnxruntime.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": onnxruntime.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "all": onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }
    options = onnxruntime.SessionOptions()
    options.graph_optimization_level = levels[optimization]
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity of two N x D arrays (1 for two all-zero rows, which agree)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    num, den = (a * b).sum(1), np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.where(num == 0, 1.0, 0.0))


def rankings(queries: np.ndarray, database: np.ndarray, depth: int) -> np.ndarray:
    """Per query, the indices of its `depth` nearest database rows by Euclidean distance (stable on ties)."""
    distances = ((queries[:, None, :].astype(np.float64) - database[None, :, :]) ** 2).sum(-1)
    return np.argsort(distances, axis=1, kind="stable")[:, :depth]


@dataclass(frozen=True)
class Parity:
    image_cosine: np.ndarray  # per checked sample
    cloud_cosine: np.ndarray
    sample_ids: list[str]
    ranking_mismatches: list[str]  # "mode: query sample" where the exported top-k differs from eager

    def failures(self) -> list[str]:
        out = [
            f"{name} encoder cosine {c:.6f} < {MIN_COSINE} on sample {sid}"
            for name, values in (("image", self.image_cosine), ("cloud", self.cloud_cosine))
            for sid, c in zip(self.sample_ids, values)
            if not c >= MIN_COSINE  # NaN fails too
        ]
        return out + [f"nearest-neighbour ranking differs from eager for {m}" for m in self.ranking_mismatches]

    def figures(self) -> dict[str, object]:
        return {
            "image_min_cosine": float(self.image_cosine.min()),
            "cloud_min_cosine": float(self.cloud_cosine.min()),
            "samples": len(self.sample_ids),
            "rankings": f"top-{min(RANK_DEPTH, len(self.sample_ids))} identical in 2D-3D, 3D-2D, 2D-2D, 3D-3D",
        }


def parity_samples(dataset: PlaceDataset, count: int) -> np.ndarray:
    """`count` samples spread evenly over the whole dataset (every run, so the retrieval has revisits)."""
    if count < 2:
        raise VxpError(f"parity needs at least 2 samples, got {count}")
    return evenly(len(dataset.samples), count)


def check_parity(
    image_net: ImageNetwork, image_cfg: ImageNetworkConfig, cloud_net: nn.Module, folder: Path,
    dataset: PlaceDataset, indices: np.ndarray, progress: bool = True, device: torch.device | str = "cpu",
) -> Parity:
    """Exported (the files in `folder`, loaded on the CPU as the service loads them) vs eager descriptors on
    `indices`, the eager networks on `device` (they are moved there)."""
    image_net, cloud_net = image_net.to(device), cloud_net.to(device)
    images = ImageCache(dataset, indices, image_cfg.image_width, image_cfg.image_height, progress=False)
    session = onnx_session(folder / IMAGE_FILE)
    scripted = torch.jit.load(str(folder / CLOUD_FILE)).eval()
    eager_img, onnx_img, eager_cloud, script_cloud = [], [], [], []
    with torch.no_grad():
        for k, i in enumerate(tqdm(indices, desc="parity", unit="sample", disable=not progress, leave=False)):
            eager_img.append(image_net(images.batch([i]).to(device))[1][0].cpu().numpy())
            onnx_img.append(session.run([IMAGE_OUTPUT], {IMAGE_INPUT: images.images[k : k + 1]})[0][0])
            cloud = cloud_tensor(dataset, i)
            eager_cloud.append(cloud_net(cloud.to(device))[0].cpu().numpy())
            script_cloud.append(scripted(cloud).numpy())
    exported = {"2D": np.stack(onnx_img), "3D": np.stack(script_cloud)}
    eager = {"2D": np.stack(eager_img), "3D": np.stack(eager_cloud)}
    ids = [dataset.samples[int(i)].id for i in indices]
    depth = min(RANK_DEPTH, len(indices))
    mismatches = []
    for q, d in (("2D", "3D"), ("3D", "2D"), ("2D", "2D"), ("3D", "3D")):
        same = (rankings(exported[q], exported[d], depth) == rankings(eager[q], eager[d], depth)).all(axis=1)
        mismatches += [f"{q}-{d} query {ids[j]}" for j in np.flatnonzero(~same)]
    return Parity(cosine(exported["2D"], eager["2D"]), cosine(exported["3D"], eager["3D"]), ids, mismatches)


def sha256_of(*paths: Path) -> str:
    digest = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()
