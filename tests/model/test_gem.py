import pytest
import torch
from torch import Tensor, nn

from model.nets.gem import GeM


def _positive(*shape: int, seed: int = 0) -> Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) + 0.05


def test_initial_p_is_three_and_learnable():
    gem = GeM()
    assert gem.p.requires_grad and gem.p.item() == pytest.approx(3.0)
    assert any(p is gem.p for p in gem.parameters())


def test_p_one_equals_mean():
    x = _positive(2, 5, 4, 3)
    gem = GeM(p=1.0).double()
    torch.testing.assert_close(gem(x), x.mean(dim=(-2, -1)))


def test_p_three_matches_the_formula():
    x = _positive(2, 5, 4, 3)
    expected = (x ** 3).mean(dim=(-2, -1)) ** (1 / 3)
    torch.testing.assert_close(GeM().double()(x), expected)


def test_large_p_approaches_max_from_below():
    x = _positive(2, 5, 4, 4)
    peak = x.amax(dim=(-2, -1))
    previous = GeM(p=1.0).double()(x)
    for p in (3.0, 10.0, 50.0, 300.0):
        pooled = GeM(p=p).double()(x)
        assert torch.all(pooled >= previous - 1e-12) and torch.all(pooled <= peak + 1e-12)
        previous = pooled
    assert torch.allclose(previous, peak, rtol=0.01)


def test_negative_inputs_are_clamped_to_eps():
    x = -torch.ones(1, 2, 3, 3)
    torch.testing.assert_close(GeM(eps=1e-6)(x), torch.full((1, 2), 1e-6))


def test_gradient_reaches_p():
    gem = GeM()
    gem(_positive(2, 5, 4, 3).float()).sum().backward()
    assert gem.p.grad is not None and torch.isfinite(gem.p.grad).all() and gem.p.grad.abs().item() > 0


def test_segments_equal_dense_pooling_per_set_and_empty_set_gives_zeros():
    gem = GeM().double()
    sizes = [3, 0, 5, 1]
    x = _positive(sum(sizes), 6)
    segment = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    pooled = gem.pool_segments(x, segment, len(sizes))
    assert pooled.shape == (4, 6)
    start = 0
    for k, n in enumerate(sizes):
        if n == 0:
            assert torch.all(pooled[k] == 0)
        else:
            dense = gem(x[start:start + n].T.reshape(1, 6, n, 1))[0]
            torch.testing.assert_close(pooled[k], dense)
        start += n


def test_no_points_at_all_gives_zeros_for_every_set():
    pooled = GeM().pool_segments(torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64), 2)
    assert torch.equal(pooled, torch.zeros(2, 4))


def test_segments_do_not_need_to_be_sorted():
    gem = GeM().double()
    x = _positive(6, 3)
    segment = torch.tensor([1, 0, 1, 2, 0, 1])
    order = torch.argsort(segment)
    torch.testing.assert_close(gem.pool_segments(x, segment, 3), gem.pool_segments(x[order], segment[order], 3))


def test_segment_gradients_are_finite_with_an_empty_set():
    gem = GeM()
    x = _positive(4, 3).float().requires_grad_()
    gem.pool_segments(x, torch.tensor([0, 0, 2, 2]), 3).sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(gem.p.grad).all() and gem.p.grad.abs().item() > 0


def test_segment_index_out_of_range_is_an_error():
    with pytest.raises(ValueError, match="segment index is >= num_segments"):
        GeM().pool_segments(torch.rand(3, 2), torch.tensor([0, 1, 5]), 2)
    with pytest.raises(ValueError, match="K x D and segment K"):
        GeM().pool_segments(torch.rand(3, 2), torch.tensor([0, 1]), 2)


class _ScriptedUser(nn.Module):
    """Calls pool_segments from scripted code, as the voxel branch does."""

    def __init__(self):
        super().__init__()
        self.gem = GeM()

    def forward(self, x: Tensor, segment: Tensor, num_segments: int) -> Tensor:
        return self.gem.pool_segments(x, segment, num_segments)


def test_both_entry_points_script():
    gem = GeM()
    scripted = torch.jit.script(gem)
    x = torch.rand(2, 4, 3, 3)
    torch.testing.assert_close(scripted(x), gem(x))
    points, segment = torch.rand(7, 4), torch.tensor([0, 0, 1, 1, 1, 3, 3])
    torch.testing.assert_close(scripted.pool_segments(points, segment, 4), gem.pool_segments(points, segment, 4))
    user = _ScriptedUser()
    torch.testing.assert_close(torch.jit.script(user)(points, segment, 4), user(points, segment, 4))
