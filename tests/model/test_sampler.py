from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.format import Calibration, Header, PlaceDataset, Sample, Thresholds
from model.data.geometry import positives
from model.errors import VxpError
from model.train.losses import TripletStats
from model.train.sampler import (
    BatchExpansion,
    PositivePairBatchSampler,
    batch_masks,
    epoch_non_zero_share,
    pair_masks,
    training_positives,
)

TRAIN = Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5)


def _route(n=40, spacing=5.0):
    """A straight road sampled every `spacing` m: positives are neighbours within 10 m."""
    xy = np.stack([np.arange(n) * spacing, np.zeros(n)], axis=1)
    yaw = np.zeros(n)
    return xy, yaw, positives(xy, yaw, xy, yaw, TRAIN)


def _all_batches(sampler):
    return [list(b) for b in sampler]


def test_batches_are_mutual_positive_pairs_without_repeats():
    xy, _, pos = _route()
    sampler = PositivePairBatchSampler(pos, BatchExpansion(start=8, maximum=8), seed=3)
    batches = _all_batches(sampler)
    assert batches
    for b in batches:
        assert len(b) % 2 == 0 and 4 <= len(b) <= 8
        assert len(set(b)) == len(b)  # no sample twice in a batch
        for a, p in zip(b[::2], b[1::2]):
            assert a != p and p in pos[a] and a in pos[p]
    seen = np.concatenate(batches)
    # every sample visited, and on a route where everyone has two neighbours almost nobody twice
    assert set(seen.tolist()) == set(range(len(xy)))
    assert len(seen) - len(set(seen.tolist())) <= 4


def test_sample_without_positive_is_never_drawn_and_indices_are_mapped():
    _, _, pos = _route(12)
    pos = [np.setdiff1d(p, [11]) if i != 11 else np.array([11]) for i, p in enumerate(pos)]  # 11: only itself
    dataset_indices = np.arange(100, 112)
    sampler = PositivePairBatchSampler(pos, BatchExpansion(start=4, maximum=4), seed=0, indices=dataset_indices)
    seen = np.concatenate(_all_batches(sampler))
    assert 111 not in seen and seen.min() >= 100


def test_asymmetric_positives_do_not_form_pairs():
    pos = [np.array([0, 1]), np.array([1]), np.array([2, 3]), np.array([2, 3]), np.array([4, 5]), np.array([4, 5])]
    sampler = PositivePairBatchSampler(pos, BatchExpansion(start=4, maximum=4), seed=1)
    for b in sampler:
        assert 0 not in b and 1 not in b  # 0 -> 1 only one way


def test_deterministic_for_seed_and_epoch():
    _, _, pos = _route()
    exp = BatchExpansion(start=8, maximum=8)
    a = PositivePairBatchSampler(pos, exp, seed=7)
    b = PositivePairBatchSampler(pos, exp, seed=7)
    first, second = _all_batches(a), _all_batches(a)
    assert first == _all_batches(b)
    assert first != second  # the next epoch reshuffles
    c = PositivePairBatchSampler(pos, exp, seed=7)
    c.set_epoch(1)
    assert _all_batches(c) == second  # a resumed run repeats epoch 1
    assert first != _all_batches(PositivePairBatchSampler(pos, exp, seed=8))
    assert len(a) == len(_all_batches(a))


def test_expansion_rule_and_cap():
    exp = BatchExpansion(start=16, rate=1.4, threshold=0.7, maximum=80)
    assert exp.next_size(16, 0.7) == 16  # at the threshold: no expansion
    sizes = [16]
    while sizes[-1] < 80:
        sizes.append(exp.next_size(sizes[-1], 0.5))
    assert sizes == [16, 22, 30, 42, 58, 80]  # int(size * 1.4), MinkLoc3D's sequence, capped
    assert exp.next_size(80, 0.0) == 80
    assert BatchExpansion(start=4, rate=1.2, maximum=256).next_size(4, 0.1) == 6  # int(4.8) = 4 would stall


def test_sampler_expands_and_batches_grow():
    _, _, pos = _route(60)
    sampler = PositivePairBatchSampler(pos, BatchExpansion(start=8, rate=1.5, threshold=0.7, maximum=12), seed=0)
    assert max(len(b) for b in sampler) == 8
    assert not sampler.expand(0.9)
    assert sampler.expand(0.2) and sampler.batch_size == 12
    assert max(len(b) for b in sampler) == 12
    assert not sampler.expand(0.0)  # capped


def test_epoch_share_pools_batches():
    stats = [TripletStats(0.1, 10, 9, 1.0, 2.0), TripletStats(0.1, 30, 3, 1.0, 2.0)]
    assert epoch_non_zero_share(stats) == pytest.approx(12 / 40)
    assert epoch_non_zero_share([]) == 1.0


def test_bad_configuration_errors():
    with pytest.raises(VxpError, match="maximum"):
        BatchExpansion(start=16, maximum=8)
    with pytest.raises(VxpError, match="rate"):
        BatchExpansion(rate=1.0)
    with pytest.raises(VxpError, match="has a positive"):
        PositivePairBatchSampler([np.array([0]), np.array([1])])
    pos = [np.array([0, 1]), np.array([0, 1])]  # a single pair: no batch can hold negatives
    with pytest.raises(VxpError, match="fewer than two positive pairs"):
        len(PositivePairBatchSampler(pos, BatchExpansion(start=4)))


def test_pair_masks_on_hand_made_layout():
    # 0 and 1: 5 m apart, same heading -> positive; 2: 5 m from 0 but turned around -> neither (within 25 m);
    # 3: 30 m from 0 -> negative, but exactly 25 m from 2 -> not (negative means beyond 25 m);
    # 4: 20 m from 0 and 15 m from 1 -> neither
    xy = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [0.0, 30.0], [20.0, 0.0]])
    yaw = np.array([0.0, 0.3, np.pi, 0.0, 0.0])
    pos, neg = pair_masks(xy, yaw, TRAIN)
    assert pos.dtype == torch.bool and pos.shape == (5, 5)
    expected_pos = {(0, 1), (1, 0)}
    assert {tuple(x) for x in torch.nonzero(pos).tolist()} == expected_pos
    assert neg[0, 3] and neg[3, 0] and neg[3, 4] and not neg[3, 2]
    assert not neg[0, 2] and not neg[0, 4] and not neg[1, 4] and not neg[0, 0]
    assert not (pos & neg).any()
    assert torch.equal(neg, neg.T)
    # |yaw difference| wraps around: 0.1 and 2 pi - 0.1 are 0.2 rad apart -> positive
    pos, _ = pair_masks(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([0.1, 2 * np.pi - 0.1]), TRAIN)
    assert pos[0, 1]


def test_pair_masks_need_a_negative_radius():
    with pytest.raises(VxpError, match="negative_m"):
        pair_masks(np.zeros((2, 2)), np.zeros(2), Thresholds(positive_m=10.0))


def _dataset(train: Thresholds):
    cal = Calibration(8, 8, 0.5, 0.5, 0.5, 0.5, tuple(tuple(float(i == j) for j in range(4)) for i in range(4)))
    header = Header("t", cal, train, Thresholds(20.0), (), ("r",))
    p = Path("/nonexistent.png")
    # a road every 5 m; sample 5 is turned around
    samples = [Sample("r", i * 1_000_000, 5.0 * i, 0.0, 0.0, np.pi if i == 5 else 0.0, p, p) for i in range(8)]
    return PlaceDataset(Path("/x"), header, samples)


def test_training_positives_and_batch_masks_from_the_header():
    # a revisit time gap in the train thresholds would make pairs one-sided: training ignores it
    ds = _dataset(Thresholds(positive_m=10.0, negative_m=25.0, yaw_rad=0.5, min_time_gap_s=10.0))
    train = np.array([1, 3, 4, 5, 7])  # positions 5, 15, 20, 25, 35 m
    pos = training_positives(ds, train)
    assert [p.tolist() for p in pos] == [[0, 1], [0, 1, 2], [1, 2], [3], [4]]  # 25 m sample faces away
    p_mask, n_mask = batch_masks(ds, [1, 3, 7])
    assert p_mask.tolist() == [[False, True, False], [True, False, False], [False, False, False]]
    assert n_mask.tolist() == [[False, False, True], [False, False, False], [True, False, False]]  # 30 m; 20 m
