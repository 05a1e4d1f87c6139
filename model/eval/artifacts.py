"""Descriptors from an artifact folder (`vxp export`'s ONNX image encoder and TorchScript cloud encoder, read through
its manifest.json; docs/artifacts.md), so that `vxp eval ARTIFACTS --dataset DS` scores a shipped model, such as
the demo's, on any place dataset without its training run. Images are resized to the encoder's input as training
resized them (the dataset's camera is the training camera's); clouds go in as stored, in the LiDAR frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.manifest import MANIFEST_FILE, ManifestError, read_manifest
from model.data.format import PlaceDataset
from model.data.loading import ImageCache, cloud_tensor
from model.errors import VxpError


def is_artifact_folder(path: Path) -> bool:
    return (Path(path) / MANIFEST_FILE).is_file()


def artifact_descriptors(folder: Path, dataset: PlaceDataset, modality: str, progress: bool = True,
                         batch_size: int = 32, image_encoder: str = "fp32") -> dict[str, np.ndarray]:
    """Per run of the dataset, one descriptor row per sample (in the run's sample order). `image_encoder`: fp32
    (image_encoder.onnx) or a variant the folder ships (its manifest's image_encoder.variants)."""
    try:
        manifest = read_manifest(folder)
    except (OSError, ManifestError) as err:
        raise VxpError(f"{folder}: not an artifact folder of `vxp export` ({err})") from None
    image, cloud = manifest.image_encoder, manifest.cloud_encoder
    if modality == "image":
        import onnxruntime

        if image_encoder != "fp32" and image_encoder not in image.variants:
            raise VxpError(f"{folder} ships no image encoder {image_encoder!r}; it has"
                           f" {', '.join(['fp32', *image.variants])}")
        file = image.file if image_encoder == "fp32" else image.variants[image_encoder].file
        session = onnxruntime.InferenceSession(str(Path(folder) / file), providers=["CPUExecutionProvider"])

        def encode(indices: np.ndarray) -> np.ndarray:
            images = ImageCache(dataset, indices, image.width, image.height, progress=False).images
            return np.concatenate([session.run([image.output], {image.input: images[start:start + batch_size]})[0]
                                   for start in range(0, len(images), batch_size)])
    else:
        module = torch.jit.load(str(Path(folder) / cloud.file), map_location="cpu").eval()

        def encode(indices: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return np.stack([module(cloud_tensor(dataset, i)).numpy() for i in indices])

    return {run: encode(dataset.run_indices(run)).astype(np.float32)
            for run in tqdm(dataset.runs, desc=f"{modality} descriptors", unit="run", disable=not progress)}
