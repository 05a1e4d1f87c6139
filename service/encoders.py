"""The two encoders of an artifact folder (docs/artifacts.md): ONNX image encoder and TorchScript cloud encoder.

The service knows the model only through this folder: the manifest says the descriptor size, the image size the
ONNX graph expects and the point-cloud range the TorchScript module crops to.
"""

from __future__ import annotations

import hashlib
import threading
import time
from pathlib import Path

import numpy as np

from common.manifest import MANIFEST_FILE, Manifest, ManifestError, read_manifest
from service import metrics
from service.batching import MicroBatcher
from service.errors import BadInput, ConfigError

FP32 = "fp32"  # the name of image_encoder.onnx among the variants
AUTO = "auto"  # the shipped variant with the largest measured speed-up, else fp32


def load_manifest(folder: Path) -> Manifest:
    """The artifact folder's manifest, read and checked by common/manifest.py; a missing or bad one is a
    ConfigError naming the problem."""
    try:
        return read_manifest(folder)
    except FileNotFoundError:
        raise ConfigError(f"{folder / MANIFEST_FILE} does not exist: --artifacts must be a folder written by"
                          " `vxp export`") from None
    except ManifestError as err:
        raise ConfigError(str(err)) from None


def model_hash(folder: Path, manifest: Manifest) -> str:
    """sha256 of the image encoder's bytes followed by the cloud encoder's, as the manifest records it."""
    digest = hashlib.sha256()
    for name in (manifest.image_encoder.file, manifest.cloud_encoder.file):
        digest.update((folder / name).read_bytes())
    return digest.hexdigest()


def choose_image_encoder(folder: Path, manifest: Manifest, wanted: str) -> tuple[str, str]:
    """The name and file of the image encoder to load: `wanted` is fp32, a shipped variant, or auto (the shipped
    variant with the largest speed-up, else fp32). A variant's file must match the sha256 its manifest records."""
    if wanted == AUTO:
        variants = manifest.image_encoder.variants
        wanted = max(variants, key=lambda n: variants[n].speedup, default=FP32)
    if wanted == FP32:
        return FP32, manifest.image_encoder.file
    variant = manifest.image_encoder.variants.get(wanted)
    if variant is None:
        raise ConfigError(f"VXP_IMAGE_ENCODER={wanted}: {folder / 'manifest.json'} ships no such image encoder; choose"
                          f" from {', '.join([AUTO, FP32, *manifest.image_encoder.variants])}")
    path = folder / variant.file
    if not path.is_file():
        raise ConfigError(f"{path} does not exist (image encoder variant {wanted} in manifest.json)")
    actual = hashlib.sha256(path.read_bytes()).hexdigest()
    if actual != variant.sha256:
        raise ConfigError(f"{path}: its sha256 is {actual}, manifest.json says {variant.sha256};"
                          " the folder was modified after export")
    return wanted, variant.file


def check_artifacts(folder: Path) -> Manifest:
    """The folder's manifest, once its encoder files exist and match the recorded model hash."""
    manifest = load_manifest(folder)
    for name in (manifest.image_encoder.file, manifest.cloud_encoder.file):
        if not (folder / name).is_file():
            raise ConfigError(f"{folder / name} does not exist (named in manifest.json)")
    actual = model_hash(folder, manifest)
    if actual != manifest.model_hash:
        raise ConfigError(
            f"{folder}: the encoders' sha256 is {actual}, manifest.json says {manifest.model_hash};"
            " the folder was modified after export"
        )
    return manifest


class Encoders:
    """Loaded encoders; `encode` is safe to call from many threads (onnxruntime and TorchScript inference are).
    Concurrent image encodes run together, up to `image_batch` images in one ONNX call (service/batching.py).
    `image_encoder` picks fp32 or a shipped variant (choose_image_encoder); `self.image_encoder` names the one
    loaded."""

    def __init__(self, folder: Path, threads: int, image_batch: int = 1, batch_window_s: float = 0.0,
                 spinning: bool = False, image_encoder: str = AUTO) -> None:
        import onnxruntime
        import torch

        self.manifest = check_artifacts(folder)
        self.image_encoder, image_file = choose_image_encoder(folder, self.manifest, image_encoder)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        # Idle intra-op threads sleep unless `spinning`: under load, spinning takes the cores that the other
        # requests' decoding needs (benchmarks/service-load.md).
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        self._image = onnxruntime.InferenceSession(str(folder / image_file), options,
                                                   providers=["CPUExecutionProvider"])
        torch.set_num_threads(threads)
        self._torch = torch
        self._cloud = torch.jit.load(str(folder / self.manifest.cloud_encoder.file), map_location="cpu").eval()
        # At most `threads` cloud encodes at once: more take no core sooner and each holds its sparse tensors
        # meanwhile; with one per concurrent request the heap's high-water mark under 50 clients, and the RSS, kept
        # climbing (benchmarks/service-soak.md).
        self._cloud_slots = threading.BoundedSemaphore(max(1, threads))
        self._images = MicroBatcher(self._run_images, image_batch, batch_window_s, "vxp-image-batches",
                                    lambda n: metrics.BATCH_SIZE.observe(n, stage="image encode"))

    def close(self) -> None:
        self._images.close()

    @property
    def model_hash(self) -> str:
        return self.manifest.model_hash

    def encode_image(self, rgb: np.ndarray) -> tuple[np.ndarray, float]:
        """The descriptor float32 [D] of a uint8 image of the encoder's input size (profiles.fit_image makes one),
        and the seconds it took."""
        encoder = self.manifest.image_encoder
        if (rgb.shape[1], rgb.shape[0]) != (encoder.width, encoder.height):
            raise ValueError(f"the image encoder takes {encoder.width} x {encoder.height}"
                             f" images, got {rgb.shape[1]} x {rgb.shape[0]}")
        start = time.perf_counter()
        descriptor = self._images.submit(np.ascontiguousarray(rgb, dtype=np.uint8))
        return self._checked("image", descriptor), time.perf_counter() - start

    def _run_images(self, images: list[np.ndarray]) -> np.ndarray:
        batch = np.stack(images)
        encoder = self.manifest.image_encoder
        return self._image.run([encoder.output], {encoder.input: batch})[0]

    def encode_cloud(self, points: np.ndarray) -> tuple[np.ndarray, float]:
        """The descriptor float32 [D] of N x 3|4 points in the encoder's LiDAR frame, and the seconds it took."""
        box = self.manifest.cloud_encoder.point_cloud_range
        low, high = np.array(box[:3]), np.array(box[3:])
        inside = ((points[:, :3] >= low) & (points[:, :3] < high)).all(axis=1)
        if not inside.any():
            raise BadInput(
                f"no point of the cloud lies inside the encoder's range {list(box)}"
                " (x_min, y_min, z_min, x_max, y_max, z_max in the LiDAR frame, metres)"
            )
        with self._cloud_slots, self._torch.inference_mode():
            start = time.perf_counter()
            tensor = self._torch.from_numpy(np.require(points, np.float32, ["C", "W"]))  # copies only if needed
            descriptor = self._cloud(tensor).numpy()
        return self._checked("cloud", descriptor), time.perf_counter() - start

    def _checked(self, modality: str, descriptor: np.ndarray) -> np.ndarray:
        descriptor = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        if descriptor.shape[0] != self.manifest.descriptor_dim:
            raise ConfigError(
                f"the {modality} encoder returned {descriptor.shape[0]} values,"
                f" manifest.json says descriptor_dim {self.manifest.descriptor_dim}"
            )
        if not np.isfinite(descriptor).all():
            raise BadInput(f"the {modality} encoder produced a non-finite descriptor for this input")
        return descriptor
