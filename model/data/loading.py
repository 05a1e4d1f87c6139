"""Samples of a place dataset as training tensors: images at the network's resolution, clouds as point tensors.

Images are decoded and resized once and kept in memory as uint8 (a 1,200-sample town at 160 x 120 is ~70 MB),
because PNG decoding would otherwise dominate CPU training time. Clouds are read from disk on demand
(a float32 .bin is read without decoding, cheaply: benchmarks/training.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from model.data.format import PlaceDataset, load_cloud, load_image


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """H x W x 3 uint8 -> height x width x 3 uint8 (bilinear, PIL), unchanged when already that size."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


class ImageCache:
    """Every image of `indices`, resized to width x height, as one uint8 array (N x H x W x 3)."""

    def __init__(self, dataset: PlaceDataset, indices: Sequence[int], width: int, height: int, progress: bool = True):
        self.indices = np.asarray(indices, dtype=np.int64)
        self.position = {int(i): k for k, i in enumerate(self.indices)}
        self.images = np.zeros((len(self.indices), height, width, 3), dtype=np.uint8)
        for k, i in enumerate(tqdm(self.indices, desc="loading images", unit="img", disable=not progress, leave=False)):
            self.images[k] = resize_image(load_image(dataset.samples[int(i)].image), width, height)

    def tensor(self, sample_index: int) -> torch.Tensor:
        """3 x H x W float in [0, 1]."""
        return torch.from_numpy(self.images[self.position[int(sample_index)]]).permute(2, 0, 1).float().div_(255.0)

    def batch(self, sample_indices: Sequence[int]) -> torch.Tensor:
        return torch.stack([self.tensor(i) for i in sample_indices])


def cloud_tensor(dataset: PlaceDataset, sample_index: int) -> torch.Tensor:
    """N x 4 float32 (x, y, z, intensity) in the LiDAR frame."""
    return torch.from_numpy(load_cloud(dataset.samples[int(sample_index)].cloud))
