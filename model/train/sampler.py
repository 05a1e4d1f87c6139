"""Stage-1 batches: a batch sampler built from positive pairs, dynamic batch expansion, and the batch's masks.

Batch-hard triplet mining needs every anchor to find a positive inside its batch, so batches are assembled
from pairs of mutually positive samples (paper, "Implementation Details"; the release's sampler is MinkLoc3D's).
Dynamic batch expansion (MinkLoc3D): when too few triplets still violate the margin, bigger batches hold harder
negatives. The paper words the rule as "more than 30% zero triplets"; that is a non-zero share below 0.7.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Sampler

from model.data.format import PlaceDataset, Thresholds
from model.data.geometry import negative_mask, positives
from model.errors import VxpError
from model.train.losses import TripletStats


@dataclass(frozen=True)
class BatchExpansion:
    """Dynamic batch expansion. Defaults: the paper's Oxford rate with the release's maximum (paper: 256)."""

    start: int = 16
    rate: float = 1.4  # 1.2 for KITTI and ViViD++
    threshold: float = 0.7  # expand when the epoch's share of non-zero triplets falls below this
    maximum: int = 80

    def __post_init__(self) -> None:
        if self.start < 4:
            raise VxpError(f"batch expansion: start must be at least 4 (two positive pairs), got {self.start}")
        if self.maximum < self.start:
            raise VxpError(f"batch expansion: maximum {self.maximum} is below start {self.start}")
        if self.rate <= 1.0:
            raise VxpError(f"batch expansion: rate must be above 1, got {self.rate}")
        if not 0.0 <= self.threshold <= 1.0:
            raise VxpError(f"batch expansion: threshold must lie in [0, 1], got {self.threshold}")

    def next_size(self, size: int, non_zero_share: float) -> int:
        """The batch size for the next epoch: int(size * rate) (MinkLoc3D), at least one pair more so that small
        sizes still grow, capped at `maximum`; unchanged while the non-zero share stays at or above threshold."""
        if non_zero_share >= self.threshold:
            return size
        return min(max(int(size * self.rate), size + 2), self.maximum)


def epoch_non_zero_share(stats: Iterable[TripletStats]) -> float:
    """Share of non-zero triplets over a whole epoch (pooled over its batches, as MinkLoc3D does)."""
    stats = list(stats)
    triplets = sum(s.num_triplets for s in stats)
    return sum(s.num_non_zero_triplets for s in stats) / triplets if triplets else 1.0


def _training_thresholds(thresholds: Thresholds) -> Thresholds:
    """Training pairs are symmetric: the revisit time gap is an evaluation rule, so it is dropped here."""
    if thresholds.negative_m is None:
        raise VxpError("the dataset header's train thresholds need negative_m to define negatives")
    return dataclasses.replace(thresholds, min_time_gap_s=None)


def training_positives(
    dataset: PlaceDataset, indices: np.ndarray, thresholds: Thresholds | None = None
) -> list[np.ndarray]:
    """For each of `indices` (e.g. the training split), the positions within `indices` of its positives under
    the header's train thresholds (itself included; the sampler ignores it)."""
    t = _training_thresholds(dataset.header.train if thresholds is None else thresholds)
    xy, yaw = dataset.positions(indices), dataset.yaws(indices)
    return positives(xy, yaw, xy, yaw, t)


def pair_masks(xy: np.ndarray, yaw: np.ndarray, thresholds: Thresholds) -> tuple[torch.Tensor, torch.Tensor]:
    """B x B positive and negative masks of one batch (positions N x 2 in metres, yaws in radians): positive
    within positive_m and yaw_rad, negative beyond negative_m, the diagonal in neither."""
    t = _training_thresholds(thresholds)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    b = len(xy)
    pos = np.zeros((b, b), dtype=bool)
    for i, p in enumerate(positives(xy, yaw, xy, yaw, t)):
        pos[i, p] = True
    neg = negative_mask(xy, xy, t.negative_m)
    np.fill_diagonal(pos, False)
    np.fill_diagonal(neg, False)
    return torch.from_numpy(pos), torch.from_numpy(neg)


def batch_masks(
    dataset: PlaceDataset, batch: Sequence[int], thresholds: Thresholds | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """`pair_masks` for a batch of dataset indices, with the header's train thresholds by default."""
    batch = np.asarray(batch, dtype=np.int64)
    t = dataset.header.train if thresholds is None else thresholds
    return pair_masks(dataset.positions(batch), dataset.yaws(batch), t)


class PositivePairBatchSampler(Sampler[list[int]]):
    """Yields batches of mutually positive pairs (a, p): batch = [a1, p1, a2, p2, ...].

    positives[i] lists the positions (0..N-1) of sample i's positives, e.g. from `training_positives`; a pair
    needs each in the other's list (self-matches ignored). `indices` maps positions to the indices yielded
    (default: the positions themselves). Each epoch walks the samples in a seeded random order; a sample not yet
    used becomes an anchor, paired preferably with an unused positive, else with any positive not already in the
    batch, else it is skipped. So no sample appears twice in a batch and each appears once per epoch unless it
    was needed as a partner again. A batch holds floor(batch_size / 2) pairs (never more than the size); the
    last, smaller batch is kept only with at least two pairs, so that its anchors can find negatives.
    Batches depend only on (seed, epoch, batch_size): to resume, restore `batch_size` and call `set_epoch`.
    """

    def __init__(
        self,
        positives: Sequence[np.ndarray],
        expansion: BatchExpansion = BatchExpansion(),
        seed: int = 0,
        indices: np.ndarray | None = None,
    ):
        self.partners = _mutual_partners(positives)
        if not any(len(p) for p in self.partners):
            raise VxpError(f"no training sample among {len(positives)} has a positive: no pair batch can be built")
        self.indices = np.arange(len(positives)) if indices is None else np.asarray(indices, dtype=np.int64)
        if len(self.indices) != len(positives):
            raise ValueError(f"indices has {len(self.indices)} entries for {len(positives)} positives lists")
        self.expansion = expansion
        self.batch_size = expansion.start
        self.seed = seed
        self.epoch = 0
        self._cache: tuple[int, int, list[list[int]]] | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def expand(self, non_zero_share: float) -> bool:
        """Apply the expansion rule after an epoch; True when the batch size grew."""
        new = self.expansion.next_size(self.batch_size, non_zero_share)
        grew, self.batch_size = new > self.batch_size, new
        return grew

    def _batches(self) -> list[list[int]]:
        key = (self.epoch, self.batch_size)
        if self._cache is None or self._cache[:2] != key:
            batches = _pair_batches(self.partners, self.batch_size // 2, np.random.default_rng([self.seed, self.epoch]))
            if not batches:
                raise VxpError(
                    f"the training samples form fewer than two positive pairs: no batch of {self.batch_size} "
                    "can be built"
                )
            self._cache = (*key, [[int(self.indices[i]) for i in b] for b in batches])
        return self._cache[2]

    def __len__(self) -> int:
        return len(self._batches())

    def __iter__(self) -> Iterator[list[int]]:
        batches = self._batches()
        self.epoch += 1
        return iter(batches)


def _mutual_partners(positives: Sequence[np.ndarray]) -> list[np.ndarray]:
    sets = [set(np.asarray(p, dtype=np.int64).tolist()) for p in positives]
    n = len(sets)
    for i, s in enumerate(sets):
        bad = [j for j in s if not 0 <= j < n]
        if bad:
            raise ValueError(f"positives[{i}] holds position {bad[0]}, outside 0..{n - 1}")
    return [np.array(sorted(j for j in s if j != i and i in sets[j]), dtype=np.int64) for i, s in enumerate(sets)]


def _pair_batches(partners: list[np.ndarray], pairs_per_batch: int, rng: np.random.Generator) -> list[list[int]]:
    used = np.zeros(len(partners), dtype=bool)
    batches: list[list[int]] = []
    batch: list[int] = []
    for anchor in rng.permutation(len(partners)):
        if used[anchor]:
            continue
        used[anchor] = True
        candidates = [p for p in partners[anchor] if p not in batch]
        fresh = [p for p in candidates if not used[p]]
        if not (fresh or candidates):
            continue
        partner = int(rng.choice(fresh or candidates))
        used[partner] = True
        batch += [int(anchor), partner]
        if len(batch) == 2 * pairs_per_batch:
            batches.append(batch)
            batch = []
    if len(batch) >= 4:
        batches.append(batch)
    return batches
