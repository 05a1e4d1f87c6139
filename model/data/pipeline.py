"""The training input pipeline: each step's batch is prepared (images taken from the cache and augmented, clouds
read from disk, augmented and voxelised) ahead of the step, in `workers` DataLoader processes, so loading overlaps
the forward and backward. With workers = 0 the batches are prepared in the training process, one by one.

A batch is prepared by `load(position, batch)` from its position in the epoch and its sample indices, with its
own random generator (`batch_generator`), so the augmentation a batch gets does not depend on how many workers
there are or which one prepared it, and a resumed epoch repeats an uninterrupted one. On CUDA the prepared
tensors are pinned, so the stage's `.to(device, non_blocking=True)` copies run asynchronously.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset


def batch_generator(seed: int, epoch: int, position: int) -> torch.Generator:
    """The random generator of one batch of one epoch."""
    return torch.Generator().manual_seed((seed * 100_003 + epoch) * 1_000_003 + position)


class _PreparedBatches(Dataset):
    def __init__(self, batches: Sequence[Any], load: Callable[[int, Any], Any]):
        self.batches, self.load = list(batches), load

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, position: int) -> Any:
        return self.load(position, self.batches[position])


def prepared(
    batches: Sequence[Any], load: Callable[[int, Any], Any], workers: int = 0, device: torch.device | str = "cpu",
    prefetch: int = 2,
) -> Iterable[Any]:
    """load(position, batch) for every batch, in order, `prefetch` batches ahead per worker."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    return DataLoader(
        _PreparedBatches(batches, load), batch_size=None, shuffle=False, num_workers=workers,
        pin_memory=torch.device(device).type == "cuda", prefetch_factor=prefetch if workers else None,
    )
