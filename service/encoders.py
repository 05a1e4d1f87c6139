"""The two encoders of an artifact folder (docs/artifacts.md): ONNX image encoder and TorchScript cloud encoder.

The service knows the model only through this folder: the manifest says the descriptor size, the image size the
ONNX graph expects and the point-cloud range the TorchScript module crops to.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.manifest import MANIFEST_FILE, ImageVariant, ManifestError, read_manifest
from service import metrics
from service.batching import MicroBatcher
from service.errors import BadInput, ConfigError
from service.profiles import TrainingCamera

FP32 = "fp32"  # the name of image_encoder.onnx among the variants
AUTO = "auto"  # the shipped variant with the largest measured speed-up, else fp32


@dataclass(frozen=True)
class Manifest:
    """What the service takes from the artifact folder's manifest (common/manifest.py defines and checks it)."""

    method: str  # vxp, or a baseline: cattaneo | liploc
    descriptor_dim: int
    metric: str
    image_file: str
    image_input: str
    image_output: str
    image_width: int
    image_height: int
    cloud_file: str
    point_cloud_range: tuple[float, float, float, float, float, float]
    camera: TrainingCamera
    model_hash: str
    image_variants: dict[str, ImageVariant]  # name -> variant (format 3; none before)

    @classmethod
    def read(cls, folder: Path) -> Manifest:
        path = folder / MANIFEST_FILE
        try:
            read = read_manifest(folder)
        except FileNotFoundError:
            raise ConfigError(f"{path} does not exist: --artifacts must be a folder written by `vxp export`") from None
        except ManifestError as err:
            raise ConfigError(str(err)) from None
        image, cloud, camera = read.image_encoder, read.cloud_encoder, read.camera
        return cls(
            method=read.method, descriptor_dim=read.descriptor_dim, metric=read.metric, image_file=image.file,
            image_input=image.input, image_output=image.output, image_width=image.width, image_height=image.height,
            cloud_file=cloud.file, point_cloud_range=cloud.point_cloud_range,
            camera=TrainingCamera(camera.image_width, camera.image_height, camera.fx, camera.fy, camera.cx, camera.cy),
            model_hash=read.model_hash, image_variants=image.variants,
        )


def model_hash(folder: Path, manifest: Manifest) -> str:
    """sha256 of the image encoder's bytes followed by the cloud encoder's, as the manifest records it."""
    digest = hashlib.sha256()
    for name in (manifest.image_file, manifest.cloud_file):
        digest.update((folder / name).read_bytes())
    return digest.hexdigest()


def choose_image_encoder(folder: Path, manifest: Manifest, wanted: str) -> tuple[str, str]:
    """The name and file of the image encoder to load: `wanted` is fp32, a shipped variant, or auto (the shipped
    variant with the largest speed-up, else fp32). A variant's file must match the sha256 its manifest records."""
    if wanted == AUTO:
        wanted = max(manifest.image_variants, key=lambda n: manifest.image_variants[n].speedup, default=FP32)
    if wanted == FP32:
        return FP32, manifest.image_file
    variant = manifest.image_variants.get(wanted)
    if variant is None:
        raise ConfigError(f"VXP_IMAGE_ENCODER={wanted}: {folder / 'manifest.json'} ships no such image encoder; choose"
                          f" from {', '.join([AUTO, FP32, *manifest.image_variants])}")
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
    manifest = Manifest.read(folder)
    for name in (manifest.image_file, manifest.cloud_file):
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
        self._cloud = torch.jit.load(str(folder / self.manifest.cloud_file), map_location="cpu").eval()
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
        if (rgb.shape[1], rgb.shape[0]) != (self.manifest.image_width, self.manifest.image_height):
            raise ValueError(f"the image encoder takes {self.manifest.image_width} x {self.manifest.image_height}"
                             f" images, got {rgb.shape[1]} x {rgb.shape[0]}")
        start = time.perf_counter()
        descriptor = self._images.submit(np.ascontiguousarray(rgb, dtype=np.uint8))
        return self._checked("image", descriptor), time.perf_counter() - start

    def _run_images(self, images: list[np.ndarray]) -> np.ndarray:
        batch = np.stack(images)
        return self._image.run([self.manifest.image_output], {self.manifest.image_input: batch})[0]

    def encode_cloud(self, points: np.ndarray) -> tuple[np.ndarray, float]:
        """The descriptor float32 [D] of N x 3|4 points in the encoder's LiDAR frame, and the seconds it took."""
        low, high = np.array(self.manifest.point_cloud_range[:3]), np.array(self.manifest.point_cloud_range[3:])
        inside = ((points[:, :3] >= low) & (points[:, :3] < high)).all(axis=1)
        if not inside.any():
            raise BadInput(
                f"no point of the cloud lies inside the encoder's range {list(self.manifest.point_cloud_range)}"
                " (x_min, y_min, z_min, x_max, y_max, z_max in the LiDAR frame, metres)"
            )
        start = time.perf_counter()
        with self._torch.inference_mode():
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
