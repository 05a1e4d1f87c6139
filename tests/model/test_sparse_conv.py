
import pytest
import spconv.pytorch as spconv  # a dev dependency: missing, the comparisons fail here rather than skip
import torch
import torch.nn.functional as F

from model.data.format import load_cloud
from model.errors import VxpError
from model.nets import sparse_conv
from model.nets.sparse_conv import (
    SparseConv3d,
    SparseTensor,
    SubMConv3d,
    densify,
    site_keys,
    sparse_conv_output_shape,
    submanifold_rulebook,
)
from model.nets.voxelize import VoxelConfig, Voxelizer
from tests.paths import KITTI_OBJECT

KITTI_SCAN = KITTI_OBJECT / "velodyne/000000.bin"
LAYERS = [("subm", 1), ("conv", 1), ("conv", 2)]


def random_sparse(shape: list[int], batch: int, density: float, channels: int, seed: int) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    indices = (torch.rand(batch, *shape, generator=g) < density).nonzero()
    indices = indices[torch.randperm(len(indices), generator=g)]  # no reliance on sorted input
    return SparseTensor(torch.randn(len(indices), channels, generator=g), indices, shape, batch)


def make_layer(kind: str, stride: int, c_in: int, c_out: int, bias: bool = True):
    if kind == "subm":
        return SubMConv3d(c_in, c_out, 3, bias=bias)
    return SparseConv3d(c_in, c_out, 3, stride=stride, padding=1, bias=bias)


def dense_reference(layer, x: SparseTensor) -> torch.Tensor:
    stride = getattr(layer, "stride", 1)
    return F.conv3d(densify(x), layer.weight, layer.bias, stride=stride, padding=1)


def at_sites(dense: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    return dense[indices[:, 0], :, indices[:, 1], indices[:, 2], indices[:, 3]]


def sorted_by_site(indices: torch.Tensor, features: torch.Tensor, shape: list[int]):
    order = torch.argsort(site_keys(indices.long(), shape))
    return indices.long()[order], features[order]


@pytest.mark.parametrize("kind,stride", LAYERS)
def test_equals_dense_convolution_at_the_active_sites(kind, stride):
    x = random_sparse([7, 9, 10], batch=2, density=0.12, channels=5, seed=stride)
    layer = make_layer(kind, stride, 5, 6)
    y = layer(x)
    dense = dense_reference(layer, x)
    assert y.spatial_shape == list(dense.shape[2:])
    torch.testing.assert_close(y.features, at_sites(dense, y.indices), rtol=1e-5, atol=1e-5)
    if kind == "subm":
        assert torch.equal(y.indices, x.indices)  # submanifold: output sites = input sites, same rows
    else:  # every other output site sees no active input: the dense result there is the bias alone
        active = torch.zeros(dense.shape[0], *dense.shape[2:], dtype=torch.bool)
        active[y.indices[:, 0], y.indices[:, 1], y.indices[:, 2], y.indices[:, 3]] = True
        reach = F.conv3d(densify(SparseTensor(torch.ones(len(x.indices), 1), x.indices, x.spatial_shape, 2)),
                         torch.ones(1, 1, 3, 3, 3), stride=stride, padding=1)[:, 0] > 0
        assert torch.equal(active, reach)


@pytest.mark.parametrize("kind,stride", LAYERS)
def test_gradients_equal_the_dense_ones(kind, stride):
    """Training's own backward (the pairs run the other way) against autograd through the dense convolution: the
    input and the weight gradients."""
    x = random_sparse([6, 7, 8], batch=2, density=0.2, channels=3, seed=7)
    layer = make_layer(kind, stride, 3, 4)
    features = x.features.clone().requires_grad_(True)
    y = layer(SparseTensor(features, x.indices, x.spatial_shape, x.batch_size))
    target = torch.randn(y.features.shape, generator=torch.Generator().manual_seed(1))
    (y.features * target).sum().backward()
    sparse_grads = features.grad.clone(), layer.weight.grad.clone(), layer.bias.grad.clone()
    layer.zero_grad()
    features.grad = None
    dense = dense_reference(layer, SparseTensor(features, x.indices, x.spatial_shape, x.batch_size))
    (at_sites(dense, y.indices) * target).sum().backward()
    for sparse, reference in zip(sparse_grads, (features.grad, layer.weight.grad, layer.bias.grad)):
        torch.testing.assert_close(sparse, reference, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind", ["subm", "conv"])
def test_backward_passes_gradcheck(kind):
    g = torch.Generator().manual_seed(3)
    x = random_sparse([4, 5, 5], batch=1, density=0.3, channels=2, seed=5)
    if kind == "subm":
        rulebook = submanifold_rulebook(x.indices, x.spatial_shape, 3)
    else:
        rulebook = sparse_conv.sparse_conv_rulebook(x.indices, x.spatial_shape, 3, 2, 1)
    features = torch.randn(len(x.indices), 2, dtype=torch.double, generator=g, requires_grad=True)
    weight = torch.randn(27, 2, 3, dtype=torch.double, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: sparse_conv.OffsetMatmul.apply(f, w, rulebook), (features, weight))


def pair_sets(rulebook) -> list[set[tuple[int, int]]]:
    """Per offset, the (input row, output row) pairs; the identity offset's every site onto itself."""
    sites = len(rulebook.out_indices)
    return [{(o, o) for o in range(sites)} if k == rulebook.identity else set(zip(i.tolist(), o.tolist()))
            for k, (i, o) in enumerate(zip(rulebook.inputs, rulebook.outputs))]


@pytest.mark.parametrize("kernel", [3, 5])
def test_a_submanifold_rulebook_pairs_every_active_neighbour_once(kernel):
    """Offset k pairs input i with output o exactly when site(i) = site(o) + k - r; the mirrored offset holds the
    same pairs the other way round, and the centre is the identity."""
    x = random_sparse([5, 6, 7], batch=2, density=0.3, channels=1, seed=4)
    rulebook = submanifold_rulebook(x.indices, x.spatial_shape, kernel)
    assert rulebook.identity == kernel**3 // 2
    row = {tuple(site): i for i, site in enumerate(x.indices.tolist())}
    offsets = sparse_conv.kernel_offsets(kernel, x.indices.device) - kernel // 2
    pairs = pair_sets(rulebook)
    for k, (dz, dy, dx) in enumerate(offsets.tolist()):
        expected = {(row[(b, z + dz, y + dy, w + dx)], o) for o, (b, z, y, w) in enumerate(x.indices.tolist())
                    if (b, z + dz, y + dy, w + dx) in row}
        assert pairs[k] == expected
        assert pairs[len(offsets) - 1 - k] == {(o, i) for i, o in expected}


@pytest.mark.parametrize("stride", [1, 2])
def test_a_regular_rulebook_finds_its_output_sites_by_grid_or_by_sort_alike(stride):
    """Output sites come from a dense grid of the output batch, or from a sort when that grid is too large."""
    x = random_sparse([6, 7, 8], batch=3, density=0.2, channels=1, seed=12)
    grid = sparse_conv.sparse_conv_rulebook(x.indices, x.spatial_shape, 3, stride, 1)
    sort = sparse_conv.sparse_conv_rulebook(x.indices, x.spatial_shape, 3, stride, 1, lookup_cells=0)
    assert torch.equal(grid.out_indices, sort.out_indices)
    assert all(torch.equal(a, b) for a, b in zip(grid.inputs + grid.outputs, sort.inputs + sort.outputs))
    assert torch.equal(site_keys(grid.out_indices, grid.out_shape).diff() > 0,
                       torch.ones(len(grid.out_indices) - 1, dtype=torch.bool))  # sorted, distinct
    for outputs in grid.outputs:  # an output reads at most one input per offset
        assert len(outputs.unique()) == len(outputs)


def test_samples_of_a_batch_do_not_interact():
    x = random_sparse([6, 6, 6], batch=2, density=0.2, channels=3, seed=8)
    layer = make_layer("conv", 2, 3, 4)
    both = layer(x)
    first = x.indices[:, 0] == 0
    alone = layer(SparseTensor(x.features[first], x.indices[first], x.spatial_shape, 1))
    keep = both.indices[:, 0] == 0
    torch.testing.assert_close(both.features[keep], alone.features)


def test_a_batch_looked_up_in_chunks_gets_the_same_table():
    """A batch whose lookup grid exceeds the cell budget is done a few batch elements at a time (the paper grid
    at large batches); the table must not depend on it, and sites on the grid's faces must not wrap around."""
    x = random_sparse([4, 5, 6], batch=5, density=0.5, channels=1, seed=11)
    keep = x.indices[:, 0] != 3  # a batch element with no sites
    indices = x.indices[keep]
    whole = submanifold_rulebook(indices, x.spatial_shape, 3)
    volume = 6 * 7 * 8  # the grid padded by one cell on every side
    for cells in (volume, 2 * volume + 1, 1):
        chunked = submanifold_rulebook(indices, x.spatial_shape, 3, lookup_cells=cells)
        assert all(torch.equal(a, b) for a, b in zip(chunked.inputs + chunked.outputs, whole.inputs + whole.outputs))
    # each site's active neighbours (itself included), counted by a dense convolution of ones
    neighbours = F.conv3d(densify(SparseTensor(torch.ones(len(indices), 1), indices, x.spatial_shape, 5)),
                          torch.ones(1, 1, 3, 3, 3), padding=1)[:, 0]
    counted = torch.bincount(torch.cat(whole.outputs), minlength=len(indices)) + 1  # + the identity
    assert torch.equal(counted, at_sites(neighbours.unsqueeze(1), indices)[:, 0].long())


def test_grid_sizes_of_the_paper_stack():
    assert sparse_conv_output_shape([110, 110, 110], 3, 2, 1) == [55, 55, 55]
    assert sparse_conv_output_shape([55, 55, 55], 3, 1, 1) == [55, 55, 55]
    assert sparse_conv_output_shape([55, 55, 55], 3, 2, 1) == [28, 28, 28]


@pytest.mark.parametrize("kind,stride", LAYERS)
def test_scripted_equals_eager(kind, stride):
    x = random_sparse([5, 6, 7], batch=2, density=0.2, channels=3, seed=9)
    layer = make_layer(kind, stride, 3, 4, bias=False)
    eager, scripted = layer(x), torch.jit.script(layer)(x)
    assert torch.equal(eager.indices, scripted.indices) and eager.spatial_shape == scripted.spatial_shape
    torch.testing.assert_close(eager.features, scripted.features, rtol=0, atol=0)


def test_empty_input_and_bad_input():
    empty = SparseTensor(torch.zeros(0, 3), torch.zeros(0, 4, dtype=torch.long), [4, 4, 4], 1)
    for kind, stride in LAYERS:
        assert make_layer(kind, stride, 3, 2)(empty).features.shape == (0, 2)
    with pytest.raises(VxpError, match="K x 3"):
        SubMConv3d(3, 2)(SparseTensor(torch.zeros(2, 4), torch.zeros(2, 4, dtype=torch.long), [4, 4, 4], 1))
    with pytest.raises(VxpError, match="odd"):
        SubMConv3d(3, 2, kernel_size=2)


# ------------------------------------------------------------------------------------------- against spconv


def spconv_pair(kind: str, stride: int, c_in: int, c_out: int):
    """An spconv layer and ours with identical weights (spconv 2.x stores C_out x k x k x k x C_in)."""
    torch.manual_seed(stride)
    if kind == "subm":
        ref = spconv.SubMConv3d(c_in, c_out, 3, bias=True)
    else:
        ref = spconv.SparseConv3d(c_in, c_out, 3, stride=stride, padding=1, bias=True)
    ours = make_layer(kind, stride, c_in, c_out)
    with torch.no_grad():
        ours.weight.copy_(ref.weight.permute(0, 4, 1, 2, 3))
        ours.bias.copy_(ref.bias)
    return ref, ours


def run_spconv_single_threaded(ref, x: SparseTensor):
    """spconv 2.3.8's CPU submanifold rulebook races with several intra-op threads (one random site per run
    gets wrong neighbours); with one thread it is exact. It also reads the raw int32 index buffer, so the
    indices must be contiguous."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return ref(spconv.SparseConvTensor(x.features, x.indices.int().contiguous(), x.spatial_shape, x.batch_size))
    finally:
        torch.set_num_threads(threads)


def assert_same_as_spconv(kind: str, stride: int, x: SparseTensor) -> None:
    ref, ours = spconv_pair(kind, stride, x.features.shape[1], 8)
    expected = run_spconv_single_threaded(ref, x)
    got = ours(x)
    torch.testing.assert_close(got.features, at_sites(dense_reference(ours, x), got.indices), rtol=1e-4, atol=1e-5)
    assert got.spatial_shape == list(expected.spatial_shape)
    exp_idx, exp_feat = sorted_by_site(expected.indices, expected.features, got.spatial_shape)
    got_idx, got_feat = sorted_by_site(got.indices, got.features, got.spatial_shape)
    assert torch.equal(exp_idx, got_idx)
    torch.testing.assert_close(got_feat, exp_feat, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind,stride", LAYERS)
def test_matches_spconv_on_random_input(kind, stride):
    assert_same_as_spconv(kind, stride, random_sparse([12, 13, 11], batch=3, density=0.05, channels=6, seed=10))


@pytest.mark.parametrize("kind,stride", LAYERS)
def test_matches_spconv_on_a_voxelised_kitti_scan(kind, stride):
    config = VoxelConfig()
    _, _, coords = Voxelizer(config).batch([torch.from_numpy(load_cloud(KITTI_SCAN))])
    features = torch.randn(len(coords), 4, generator=torch.Generator().manual_seed(11))
    assert_same_as_spconv(kind, stride, SparseTensor(features, coords, config.spatial_shape, 1))
