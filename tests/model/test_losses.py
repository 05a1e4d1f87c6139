import math

import pytest
import torch

from model.train.losses import batch_hard_triplet_loss, cross_modal_contrast, global_loss, local_loss


def _masks(pos_pairs, neg_pairs, b):
    pos = torch.zeros(b, b, dtype=torch.bool)
    neg = torch.zeros(b, b, dtype=torch.bool)
    for i, j in pos_pairs:
        pos[i, j] = pos[j, i] = True
    for i, j in neg_pairs:
        neg[i, j] = neg[j, i] = True
    return pos, neg


# Four points on a line: 0 at x=0, 1 at x=1, 2 at x=1.2, 3 at x=3.
LINE = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.2, 0.0], [3.0, 0.0]])


def test_triplet_hand_computed_hardest_positive_and_negative():
    # 0's positives: 1 (d=1) and 3 (d=3) -> hardest 3; negative: 2 (d=1.2).
    # 2's positive: none (kept out); 1's positive: 0 (d=1), negative 2 (d=0.2); 3's positive 0 (d=3), no negative.
    pos, neg = _masks([(0, 1), (0, 3)], [(0, 2), (1, 2)], 4)
    loss, stats = batch_hard_triplet_loss(LINE, pos, neg, margin=0.3)
    # anchor 0: 3 - 1.2 + 0.3 = 2.1 ; anchor 1: 1 - 0.2 + 0.3 = 1.1 ; anchor 2: pos none -> dropped
    # anchor 3: neg none -> dropped
    assert stats.num_triplets == 2
    assert stats.num_non_zero_triplets == 2
    assert loss.item() == pytest.approx((2.1 + 1.1) / 2, abs=1e-5)
    assert stats.mean_positive_distance == pytest.approx(2.0, abs=1e-5)
    assert stats.mean_negative_distance == pytest.approx(0.7, abs=1e-5)
    assert stats.non_zero_share == 1.0


def test_triplet_margin_zero_triplets_are_not_averaged_in():
    # anchor 0: pos 1 (d=1), neg 3 (d=3): 1 - 3 + m ; anchor 1: pos 0 (1), neg 2 (0.2): 1 - 0.2 + m
    pos, neg = _masks([(0, 1)], [(0, 3), (1, 2)], 4)
    loss, stats = batch_hard_triplet_loss(LINE, pos, neg, margin=0.3)
    assert (stats.num_triplets, stats.num_non_zero_triplets) == (2, 1)  # anchor 0 satisfies the margin
    assert stats.non_zero_share == 0.5
    assert loss.item() == pytest.approx(1.1, abs=1e-5)
    loss, stats = batch_hard_triplet_loss(LINE, pos, neg, margin=2.5)  # now anchor 0 violates it too
    assert stats.num_non_zero_triplets == 2
    assert loss.item() == pytest.approx(((1 - 3 + 2.5) + (1 - 0.2 + 2.5)) / 2, abs=1e-5)


def test_triplet_all_satisfied_gives_zero_differentiable_loss():
    x = LINE.clone().requires_grad_(True)
    pos, neg = _masks([(0, 1)], [(0, 3)], 4)
    loss, stats = batch_hard_triplet_loss(x, pos, neg, margin=0.3)
    assert loss.item() == 0.0 and stats.num_non_zero_triplets == 0
    loss.backward()
    assert torch.all(x.grad == 0)


def test_triplet_without_any_triplet_and_diagonal_ignored():
    eye = torch.eye(4, dtype=torch.bool)
    loss, stats = batch_hard_triplet_loss(LINE, eye, torch.zeros(4, 4, dtype=torch.bool))
    assert stats.num_triplets == 0 and loss.item() == 0.0
    assert stats.non_zero_share == 1.0 and math.isnan(stats.mean_positive_distance)


def test_triplet_gradient_is_finite_for_identical_descriptors():
    x = torch.zeros(4, 3, requires_grad=True)  # every distance is zero
    pos, neg = _masks([(0, 1), (2, 3)], [(0, 2), (0, 3), (1, 2), (1, 3)], 4)
    loss, _ = batch_hard_triplet_loss(x, pos, neg)
    loss.backward()
    assert loss.item() == pytest.approx(0.3) and torch.isfinite(x.grad).all()


def test_triplet_rejects_bad_masks():
    pos, neg = _masks([(0, 1)], [(0, 1)], 4)
    with pytest.raises(ValueError, match="both positive and negative"):
        batch_hard_triplet_loss(LINE, pos, neg)
    with pytest.raises(ValueError, match="positive_mask"):
        batch_hard_triplet_loss(LINE, pos.float(), neg)


def _map():
    # B=1, D=2, 2 x 3 map; pixel (v, u) holds (10 v + u, 0)
    m = torch.zeros(1, 2, 2, 3)
    for vv in range(2):
        for uu in range(3):
            m[0, 0, vv, uu] = 10 * vv + uu
    return m


def test_local_loss_hand_computed_weighted_mean():
    image_map = _map()
    # voxel 0 at (v=1, u=2): target (12, 0), feature (12.5, 0): smooth L1 per channel (0.125, 0) -> mean 0.0625
    # voxel 1 at (v=0, u=0): target (0, 0), feature (3, 0): per channel (2.5, 0) -> mean 1.25
    feats = torch.tensor([[12.5, 0.0], [3.0, 0.0]])
    zeros = torch.zeros(2, dtype=torch.long)
    loss = local_loss(feats, image_map, zeros, torch.tensor([1, 0]), torch.tensor([2, 0]), torch.tensor([2.0, 4.0]))
    expected = (0.0625 / 2 + 1.25 / 4) / (1 / 2 + 1 / 4)
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_local_loss_closer_voxel_with_same_error_counts_more():
    image_map = _map()
    # Two voxels, same pixel: one exact (error 0), one with error; swap which is closer.
    feats = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    idx = torch.zeros(2, dtype=torch.long)
    erroneous_close = local_loss(feats, image_map, idx, idx, idx, torch.tensor([10.0, 1.0]))
    erroneous_far = local_loss(feats, image_map, idx, idx, idx, torch.tensor([1.0, 10.0]))
    assert erroneous_close.item() > erroneous_far.item()
    # and in the gradient: per-voxel gradients scale with inverse depth
    feats = torch.tensor([[2.0, 0.0], [2.0, 0.0]], requires_grad=True)
    local_loss(feats, image_map, idx, idx, idx, torch.tensor([1.0, 4.0])).backward()
    assert feats.grad[0, 0].item() == pytest.approx(4 * feats.grad[1, 0].item())


def test_local_loss_gradient_reaches_every_voxel_but_not_the_image_map():
    image_map = _map().requires_grad_(True)
    feats = torch.randn(5, 2, requires_grad=True)
    idx = torch.zeros(5, dtype=torch.long)  # all five collide on one pixel: no z-buffer, all get gradient
    loss = local_loss(feats, image_map, idx, idx, idx, torch.arange(1.0, 6.0))
    loss.backward()
    assert image_map.grad is None
    assert torch.all(feats.grad.abs().sum(dim=1) > 0)


def test_local_loss_empty_and_bad_input():
    feats = torch.zeros(0, 2, requires_grad=True)
    empty = torch.zeros(0, dtype=torch.long)
    loss = local_loss(feats, _map(), empty, empty, empty, torch.zeros(0))
    assert loss.item() == 0.0 and loss.requires_grad
    one = torch.zeros(1, dtype=torch.long)
    with pytest.raises(ValueError, match="depth must be positive"):
        local_loss(torch.zeros(1, 2), _map(), one, one, one, torch.tensor([0.0]))
    with pytest.raises(ValueError, match="u indices"):
        local_loss(torch.zeros(1, 2), _map(), one, one, torch.tensor([3]), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="image_map"):
        local_loss(torch.zeros(1, 3), _map(), one, one, one, torch.tensor([1.0]))


def test_global_loss_value_and_frozen_target():
    image = torch.tensor([[0.0, 0.0], [1.0, 1.0]], requires_grad=True)
    cloud = torch.tensor([[0.5, 3.0], [1.0, 1.0]], requires_grad=True)
    loss = global_loss(cloud, image)
    # element losses: 0.125, 2.5, 0, 0 -> mean
    assert loss.item() == pytest.approx((0.125 + 2.5) / 4)
    loss.backward()
    assert image.grad is None and cloud.grad is not None
    with pytest.raises(ValueError, match="same shape"):
        global_loss(cloud, image[:1])


def test_cross_modal_contrast_hand_computed_and_masked_bank_rows_ignored():
    cloud = torch.tensor([[0.0, 0.0]], requires_grad=True)
    own = torch.tensor([[1.0, 0.0]])  # squared distance 1
    bank = torch.tensor([[0.0, 2.0], [1.0, 0.0], [0.0, 0.5]])  # 4; the same place as `own`; 0.25 (masked out)
    negatives = torch.tensor([[True, False, False]])
    loss = cross_modal_contrast(cloud, own, bank, negatives, temperature=2.0)
    expected = -math.log(math.exp(-1 / 2) / (math.exp(-1 / 2) + math.exp(-4 / 2)))
    assert float(loss) == pytest.approx(expected, rel=1e-6)
    loss.backward()
    assert cloud.grad is not None and float(cloud.grad[0, 0]) < 0  # pulled towards its own image descriptor


def test_cross_modal_contrast_pushes_a_descriptor_off_another_places_image():
    bank = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    near_other = cross_modal_contrast(torch.tensor([[0.1, 0.9]]), bank[:1], bank, torch.tensor([[False, True]]), 1.0)
    near_own = cross_modal_contrast(torch.tensor([[0.9, 0.1]]), bank[:1], bank, torch.tensor([[False, True]]), 1.0)
    assert float(near_own) < float(near_other)
    with pytest.raises(ValueError, match="B x N bool"):
        cross_modal_contrast(torch.zeros(2, 2), torch.zeros(2, 2), bank, torch.ones(1, 2, dtype=torch.bool), 1.0)


def test_clip_loss_matches_its_definition() -> None:
    from model.train.losses import clip_loss

    torch.manual_seed(0)
    image, cloud = torch.randn(5, 8), torch.randn(5, 8)
    # written out row by row: soft targets from the mean same-modality similarity, cross-entropy both ways
    logits = cloud @ image.T / 0.5
    targets = torch.softmax((image @ image.T + cloud @ cloud.T) / 2 * 0.5, dim=1)
    rows = [-(targets[i] * torch.log_softmax(logits[i], 0)).sum() for i in range(5)]
    columns = [-(targets.T[i] * torch.log_softmax(logits.T[i], 0)).sum() for i in range(5)]
    expected = torch.stack([(r + c) / 2 for r, c in zip(rows, columns)]).mean()
    assert torch.allclose(clip_loss(image, cloud, 0.5), expected, atol=1e-6)


def test_clip_loss_is_small_for_matched_pairs_and_large_for_shuffled_ones() -> None:
    from model.train.losses import clip_loss

    pairs = 4.0 * torch.eye(6, 16)  # six places, far apart, each image equal to its scan
    matched = float(clip_loss(pairs, pairs))
    shuffled = float(clip_loss(pairs, pairs.roll(1, dims=0)))
    assert matched < 1e-3 and shuffled > 10
    with pytest.raises(ValueError, match="one shape"):
        clip_loss(pairs, pairs[:3])
