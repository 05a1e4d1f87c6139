"""sparse_backend spconv (model/nets/spconv_backend.py) against the torch backend: the same parameters, outputs
and gradients, state_dicts that load both ways, and a network trained with spconv exporting through TorchScript.
spconv is a dev dependency: these tests fail, not skip, without it. Its CPU build runs single-threaded."""

import sys

import pytest
import spconv.pytorch  # noqa: F401  (a dev dependency: missing, it fails here)
import torch

from export.artifacts import export_cloud_encoder
from model.errors import VxpError
from model.nets import spconv_backend
from model.nets.cloud_network import CloudNetwork
from model.nets.sparse_conv import SparseTensor
from model.nets.voxel_network import VoxelNetwork
from tests.model import test_cloud_network as cloud_tests
from tests.model.test_sparse_conv import LAYERS, make_layer, random_sparse, sorted_by_site
from tests.model.test_voxel_network import NARROW, SMALL_GRID, cloud, run

FEATURES = {"rtol": 1e-4, "atol": 1e-5}  # the tolerances of test_sparse_conv.py
MIN_COSINE = 0.999


@pytest.fixture(autouse=True)
def single_thread():
    """spconv's CPU kernels are only exact single-threaded (the layers refuse more threads)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def spconv_layer(kind: str, stride: int, c_in: int, c_out: int, bias: bool = True):
    if kind == "subm":
        return spconv_backend.SubMConv3d(c_in, c_out, 3, bias=bias)
    return spconv_backend.SparseConv3d(c_in, c_out, 3, stride=stride, padding=1, bias=bias)


def by_site(y: SparseTensor):
    """Sites and features sorted by site: regular layers of the two backends order their output sites differently."""
    return sorted_by_site(y.indices, y.features, y.spatial_shape)


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return torch.nn.functional.cosine_similarity(a.flatten().double(), b.flatten().double(), dim=0).item()


@pytest.mark.parametrize("kind,stride", LAYERS)
def test_a_layer_gives_the_same_outputs_and_gradients(kind, stride):
    x = random_sparse([12, 13, 11], batch=3, density=0.05, channels=6, seed=20 + stride)
    torch.manual_seed(stride)
    ours, theirs = make_layer(kind, stride, 6, 8), spconv_layer(kind, stride, 6, 8)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    outputs, grads = [], []
    for layer in (ours, theirs):
        features = x.features.clone().requires_grad_(True)
        y = layer(SparseTensor(features, x.indices, x.spatial_shape, x.batch_size))
        if kind == "subm":  # output sites = input sites, in their order, on both
            assert y.indices is x.indices
        sites, out = by_site(y)
        target = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))  # the same per site
        (out * target).sum().backward()
        outputs.append((sites, out.detach(), y.spatial_shape))
        grads.append((features.grad, layer.weight.grad, layer.bias.grad))
    assert torch.equal(outputs[0][0], outputs[1][0]) and outputs[0][2] == outputs[1][2]
    torch.testing.assert_close(outputs[1][1], outputs[0][1], **FEATURES)
    for got, expected in zip(grads[1], grads[0]):  # input features, weight, bias
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)


def test_layers_have_our_parameters_and_take_empty_input():
    for kind, stride in LAYERS:
        ours, theirs = make_layer(kind, stride, 3, 5), spconv_layer(kind, stride, 3, 5)
        shapes = [{k: v.shape for k, v in layer.state_dict().items()} for layer in (ours, theirs)]
        assert shapes[0] == shapes[1]
        assert theirs.weight.shape == (5, 3, 3, 3, 3)  # torch.nn.Conv3d's layout, not spconv's
        empty = SparseTensor(torch.zeros(0, 3), torch.zeros(0, 4, dtype=torch.long), [4, 4, 4], 1)
        assert theirs(empty).features.shape == (0, 5)


def test_submanifold_layers_of_a_stage_share_spconv_pairs():
    x = random_sparse([8, 9, 10], batch=2, density=0.1, channels=4, seed=3)
    first, second = spconv_layer("subm", 1, 4, 4), spconv_layer("subm", 1, 4, 4)
    rulebook = first.rulebook(x)
    y = first(x, rulebook)
    pairs = rulebook.indice_dict[spconv_backend.INDICE_KEY]
    shared = second(y, rulebook)
    assert rulebook.indice_dict[spconv_backend.INDICE_KEY] is pairs  # reused, not rebuilt
    torch.testing.assert_close(shared.features, second(y).features, rtol=0, atol=0)
    with pytest.raises(VxpError, match="built for these sites"):
        second(random_sparse([8, 9, 10], batch=2, density=0.1, channels=4, seed=4), rulebook)


def test_cpu_spconv_refuses_several_threads():
    x = random_sparse([6, 6, 6], batch=1, density=0.2, channels=2, seed=5)
    torch.set_num_threads(2)
    with pytest.raises(VxpError, match="set_num_threads"):
        spconv_layer("subm", 1, 2, 2)(x)


def voxel_networks(seed: int):
    """A torch and an spconv VoxelNetwork, the second with the first's state_dict."""
    torch.manual_seed(seed)
    ours = VoxelNetwork(SMALL_GRID, NARROW)
    theirs = VoxelNetwork(SMALL_GRID, NARROW, sparse_backend="spconv")
    theirs.load_state_dict(ours.state_dict(), strict=True)
    return ours, theirs


def test_voxel_networks_agree_in_outputs_and_gradients():
    ours, theirs = voxel_networks(0)
    assert isinstance(theirs.encoder2.blocks[0].conv, spconv_backend.SubMConv3d)
    assert isinstance(theirs.conv_out.conv, spconv_backend.SparseConv3d)
    clouds = [cloud(600, 0), cloud(300, 1)]
    outputs, grads = [], []
    for net in (ours, theirs):  # training mode: BatchNorm on the batch statistics, which the site order leaves alone
        y = run(net, clouds)
        sites, out = by_site(y)
        target = torch.randn(out.shape, generator=torch.Generator().manual_seed(2))
        (out * target).sum().backward()
        outputs.append((sites, out.detach()))
        grads.append({name: p.grad for name, p in net.named_parameters()})
    assert torch.equal(outputs[0][0], outputs[1][0])
    assert outputs[0][1].abs().max() > 0.1  # live features, not a stack of zeros
    torch.testing.assert_close(outputs[1][1], outputs[0][1], **FEATURES)
    for name, expected in grads[0].items():
        got = grads[1][name]
        assert expected.norm() > 0, name
        assert cosine(got, expected) >= MIN_COSINE, name
    # the BatchNorm statistics that training mode updated, and the parameters, load back into the torch backend
    back = VoxelNetwork(SMALL_GRID, NARROW)
    back.load_state_dict(theirs.state_dict(), strict=True)
    for key, value in ours.state_dict().items():
        torch.testing.assert_close(back.state_dict()[key], value, **FEATURES)


def calibrate_batch_norm(net: torch.nn.Module, batch) -> None:
    """Running statistics = one training-mode batch's, so that eval-mode features are live (fresh statistics and
    a tiny network leave nearly every feature at zero after the ReLUs)."""
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.reset_running_stats()
            module.momentum = None  # a cumulative average: after one batch, that batch's statistics
    net.train()
    with torch.no_grad():
        net(batch)


def test_an_spconv_trained_network_loads_into_the_torch_backend_and_exports(tmp_path):
    torch.manual_seed(0)
    trained = CloudNetwork(cloud_tests.CAMERA, cloud_tests.SMALL, sparse_backend="spconv")
    batch = [cloud_tests.cloud(600, 10), cloud_tests.cloud(500, 11)]
    optimizer = torch.optim.SGD(trained.parameters(), lr=0.1)
    trained.train()
    trained(batch).square().sum().backward()
    optimizer.step()
    calibrate_batch_norm(trained, batch)
    trained.eval()

    exported = CloudNetwork(cloud_tests.CAMERA, cloud_tests.SMALL)  # the torch backend, as export builds it
    exported.load_state_dict(trained.state_dict(), strict=True)
    path = tmp_path / "cloud_encoder.pt"
    export_cloud_encoder(exported, path)
    scripted = torch.jit.load(str(path))
    for points in (batch[0], cloud_tests.cloud(400, 12)):
        with torch.no_grad():
            expected = trained(points)[0]
            got = scripted(points)
        assert not torch.allclose(expected, trained.head.bias, atol=1e-3)  # voxels were pooled
        torch.testing.assert_close(got, expected, **FEATURES)


def test_bf16_autocast_on_cpu_runs_spconv_in_fp32():
    """spconv's CPU build has no bf16 kernels: under the stages' CPU autocast its layers run in fp32."""
    _, theirs = voxel_networks(1)
    clouds = [cloud(600, 2)]
    with torch.no_grad():
        full = run(theirs, clouds)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = run(theirs, clouds)
    assert mixed.features.dtype == torch.float32
    sites, a = by_site(full)
    mixed_sites, b = by_site(mixed)
    assert torch.equal(sites, mixed_sites)
    assert not torch.equal(a, b) and cosine(a, b) >= 0.999  # the VFE ran in bf16, the sparse layers in fp32


def test_a_missing_spconv_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "spconv", None)  # what an import finds when the package is not installed
    monkeypatch.setitem(sys.modules, "spconv.pytorch", None)
    message = "the spconv package is not installed; pip install spconv-cu12x"
    with pytest.raises(VxpError, match=message):
        VoxelNetwork(SMALL_GRID, NARROW, sparse_backend="spconv")
    with pytest.raises(VxpError, match=message):
        CloudNetwork(cloud_tests.CAMERA, cloud_tests.SMALL, sparse_backend="spconv")
    with pytest.raises(VxpError, match=message):
        spconv_backend.SubMConv3d(2, 3)
    VoxelNetwork(SMALL_GRID, NARROW)  # the torch backend needs nothing of spconv
    with pytest.raises(VxpError, match="sparse_backend must be one of torch, spconv"):
        VoxelNetwork(SMALL_GRID, NARROW, sparse_backend="minkowski")
