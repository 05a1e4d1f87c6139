"""VGG16 and ResNet-50 trunks (the image backbones of the Cattaneo et al. 2020 and LIP-Loc baselines)."""

import io
import math

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import nn

from model.errors import VxpError
from model.nets.resnet import ResNet50Features, load_resnet50_weights
from model.nets.vgg import VGG16Features, load_vgg16_weights

# Indices of the 13 convs in torchvision's `vgg16().features` (ReLU after each, max-pools at 4, 9, 16, 23, 30).
VGG16_CONV_INDICES = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
VGG16_CONV_CHANNELS = (64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512)
# Written out: torchvision's vgg16 state dict keys, less the 6 `classifier.{0,3,6}.{weight,bias}` ones.
VGG16_FEATURE_KEYS = [
    "features.0.weight", "features.0.bias", "features.2.weight", "features.2.bias",
    "features.5.weight", "features.5.bias", "features.7.weight", "features.7.bias",
    "features.10.weight", "features.10.bias", "features.12.weight", "features.12.bias",
    "features.14.weight", "features.14.bias", "features.17.weight", "features.17.bias",
    "features.19.weight", "features.19.bias", "features.21.weight", "features.21.bias",
    "features.24.weight", "features.24.bias", "features.26.weight", "features.26.bias",
    "features.28.weight", "features.28.bias",
]
BN_KEYS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def torchvision_resnet50_trunk_keys() -> list[str]:
    """torchvision's resnet50 state dict keys without fc, in registration order, from the architecture."""
    def bn(prefix: str) -> list[str]:
        return [f"{prefix}.{k}" for k in BN_KEYS]

    keys = ["conv1.weight", *bn("bn1")]
    for layer, blocks in zip((1, 2, 3, 4), (3, 4, 6, 3)):
        for block in range(blocks):
            p = f"layer{layer}.{block}"
            for i in (1, 2, 3):
                keys += [f"{p}.conv{i}.weight", *bn(f"{p}.bn{i}")]
            if block == 0:  # every layer's first block changes the channel count (layer1: 64 -> 256)
                keys += [f"{p}.downsample.0.weight", *bn(f"{p}.downsample.1")]
    return keys


@pytest.fixture(scope="module")
def vgg() -> VGG16Features:
    torch.manual_seed(0)
    return VGG16Features().eval()


@pytest.fixture(scope="module")
def resnet() -> ResNet50Features:
    torch.manual_seed(0)
    return ResNet50Features().eval()


def _input(batch: int = 2) -> torch.Tensor:
    return torch.rand(batch, 3, 64, 96, generator=torch.Generator().manual_seed(1))


def test_vgg16_shapes_and_stride(vgg):
    assert vgg.out_channels == 512 and vgg.stride == 16
    with torch.no_grad():
        assert vgg.forward_features(_input()).shape == (2, 512, 4, 6)
        assert vgg(_input()).shape == (2, 512, 4, 6)


def test_resnet50_shapes_and_stride(resnet):
    assert resnet.out_channels == 2048 and resnet.stride == 32
    with torch.no_grad():
        assert resnet.forward_features(_input()).shape == (2, 2048, 2, 3)
        assert resnet(_input()).shape == (2, 2048, 2, 3)


def test_vgg16_keys_and_shapes_are_torchvisions(vgg):
    state = vgg.state_dict()
    assert list(state) == VGG16_FEATURE_KEYS
    channels = 3
    for index, out in zip(VGG16_CONV_INDICES, VGG16_CONV_CHANNELS):
        assert state[f"features.{index}.weight"].shape == (out, channels, 3, 3)
        assert state[f"features.{index}.bias"].shape == (out,)
        channels = out
    # torchvision's vgg16 has 138,357,544 parameters, of which the classifier holds 123,642,856.
    assert sum(p.numel() for p in vgg.parameters()) == 14_714_688
    # The cut: the last module is conv5_3's ReLU; four max-pools remain (stride 16).
    assert len(vgg.features) == 30 and isinstance(vgg.features[29], nn.ReLU)
    assert sum(isinstance(m, nn.MaxPool2d) for m in vgg.features) == 4


def test_resnet50_keys_and_shapes_are_torchvisions(resnet):
    state = resnet.state_dict()
    expected = torchvision_resnet50_trunk_keys()
    # 53 convs (1 stem + 16 blocks x 3 + 4 shortcuts), 1 entry each; 53 BatchNorms, 5 entries each.
    assert len(expected) == 53 + 53 * 5 == 318
    assert list(state) == expected
    shapes = {
        "conv1.weight": (64, 3, 7, 7),
        "layer1.0.conv1.weight": (64, 64, 1, 1),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer1.1.conv1.weight": (64, 256, 1, 1),
        "layer2.0.conv2.weight": (128, 128, 3, 3),
        "layer3.0.downsample.0.weight": (1024, 512, 1, 1),
        "layer3.5.conv3.weight": (1024, 256, 1, 1),
        "layer4.0.downsample.1.running_mean": (512 * 4,),
        "layer4.2.bn3.running_var": (2048,),
        "layer4.2.bn3.num_batches_tracked": (),
    }
    assert {k: tuple(state[k].shape) for k in shapes} == shapes
    # torchvision's resnet50 has 25,557,032 parameters; fc holds 2048 * 1000 + 1000 of them.
    assert sum(p.numel() for p in resnet.parameters()) == 25_557_032 - 2_049_000


def test_resnet50_strides_on_the_3x3_conv_as_torchvision_v1_5(resnet):
    for name in ("layer2", "layer3", "layer4"):
        block = getattr(resnet, name)[0]
        assert block.conv1.stride == (1, 1) and block.conv2.stride == (2, 2)
        assert block.downsample[0].stride == (2, 2)
    assert resnet.layer1[0].conv2.stride == (1, 1) and resnet.layer1[0].downsample[0].stride == (1, 1)
    assert resnet.layer2[1].downsample is None


def test_torchvision_initialisation(vgg, resnet):
    conv = vgg.features[28]  # kaiming normal, fan_out, relu gain: std sqrt(2 / (512 * 9)); PyTorch's default ~0.0085
    assert conv.weight.std().item() == pytest.approx(math.sqrt(2 / (512 * 9)), rel=0.02)
    assert all(torch.count_nonzero(vgg.features[i].bias) == 0 for i in VGG16_CONV_INDICES)
    conv = resnet.layer3[0].conv2
    assert conv.weight.std().item() == pytest.approx(math.sqrt(2 / (256 * 9)), rel=0.02)
    bns = [m for m in resnet.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(bns) == 53
    assert all(torch.all(m.weight == 1) and torch.all(m.bias == 0) for m in bns)


def _round_trip(model_class, loader, model, tmp_path):
    torch.save(model.state_dict(), tmp_path / "weights.pth")
    torch.manual_seed(123)
    fresh = model_class().eval()
    x = _input(1)
    with torch.no_grad():
        assert not torch.allclose(fresh(x), model(x))
        loader(fresh, tmp_path / "weights.pth")
        torch.testing.assert_close(fresh(x), model(x), rtol=0, atol=0)


def test_vgg16_weights_round_trip(vgg, tmp_path):
    _round_trip(VGG16Features, load_vgg16_weights, vgg, tmp_path)


def test_resnet50_weights_round_trip(resnet, tmp_path):
    _round_trip(ResNet50Features, load_resnet50_weights, resnet, tmp_path)


@pytest.mark.parametrize("which", ["vgg", "resnet"])
def test_a_missing_key_a_wrong_shape_or_an_unknown_key_is_an_error(which, vgg, resnet, tmp_path):
    model, model_class, loader, key = {
        "vgg": (vgg, VGG16Features, load_vgg16_weights, "features.19.bias"),
        "resnet": (resnet, ResNet50Features, load_resnet50_weights, "layer3.4.bn2.running_mean"),
    }[which]
    fresh = model_class()
    before = {k: v.clone() for k, v in fresh.state_dict().items()}
    state = model.state_dict()
    missing = {k: v for k, v in state.items() if k != key}
    torch.save(missing, tmp_path / "missing.pth")
    with pytest.raises(VxpError, match=f"missing.pth: .*missing keys: {key}"):
        loader(fresh, tmp_path / "missing.pth")
    torch.save({**state, key: torch.zeros(7)}, tmp_path / "shape.pth")
    with pytest.raises(VxpError, match=rf"shape.pth: .*wrong shapes: {key} \(checkpoint \(7,\)"):
        loader(fresh, tmp_path / "shape.pth")
    torch.save({**state, "layer5.weight": torch.zeros(1)}, tmp_path / "unknown.pth")
    with pytest.raises(VxpError, match=r"unknown\.pth: .*unexpected keys: layer5\.weight"):
        loader(fresh, tmp_path / "unknown.pth")
    # A failed load leaves the model as it was.
    assert all(torch.equal(v, before[k]) for k, v in fresh.state_dict().items())


@pytest.mark.parametrize("loader, model_class", [(load_vgg16_weights, VGG16Features),
                                                 (load_resnet50_weights, ResNet50Features)])
def test_absent_or_unreadable_files_are_errors(loader, model_class, tmp_path):
    model = model_class()
    with pytest.raises(VxpError, match=r"absent\.pth: .*not found"):
        loader(model, tmp_path / "absent.pth")
    (tmp_path / "corrupt.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(VxpError, match=r"corrupt\.pth: cannot read checkpoint"):
        loader(model, tmp_path / "corrupt.pth")
    torch.save([torch.zeros(1)], tmp_path / "list.pth")
    with pytest.raises(VxpError, match=r"list\.pth: not a state dict"):
        loader(model, tmp_path / "list.pth")
    torch.save({"conv1.weight": "text"}, tmp_path / "text.pth")
    with pytest.raises(VxpError, match=r"text\.pth: not a state dict of tensors: conv1\.weight"):
        loader(model, tmp_path / "text.pth")


def test_vgg16_classifier_keys_are_dropped(vgg, tmp_path):
    # torchvision's vgg16 checkpoint: features.* then classifier.{0,3,6}; small stand-ins for the 4096-wide
    # layers (the loader drops them whatever their shape), so the file stays small.
    classifier = {f"classifier.{i}.{p}": torch.zeros(3) for i in (0, 3, 6) for p in ("weight", "bias")}
    torch.save({**vgg.state_dict(), **classifier}, tmp_path / "vgg16.pth")
    fresh = VGG16Features()
    load_vgg16_weights(fresh, tmp_path / "vgg16.pth")
    assert all(torch.equal(v, vgg.state_dict()[k]) for k, v in fresh.state_dict().items())


def test_resnet50_fc_keys_are_dropped_and_old_files_without_num_batches_tracked_load(resnet, tmp_path):
    state = {k: v for k, v in resnet.state_dict().items() if not k.endswith("num_batches_tracked")}
    assert len(state) == 318 - 53
    state.update({"fc.weight": torch.zeros(1000, 2048), "fc.bias": torch.zeros(1000)})
    torch.save(state, tmp_path / "resnet50.pth")
    fresh = ResNet50Features()
    fresh.layer1[0].bn1.num_batches_tracked.fill_(5)
    load_resnet50_weights(fresh, tmp_path / "resnet50.pth")
    loaded = fresh.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in state.items() if not k.startswith("fc."))
    assert loaded["layer1.0.bn1.num_batches_tracked"].item() == 0


@pytest.mark.parametrize("which", ["vgg", "resnet"])
def test_scripts_and_exports_to_onnx(which, vgg, resnet):
    model = {"vgg": vgg, "resnet": resnet}[which]
    x = _input()
    with torch.no_grad():
        expected = model.forward_features(x)
        scripted = torch.jit.script(model)
        torch.testing.assert_close(scripted.forward_features(x), expected)
        torch.testing.assert_close(scripted(x), expected)
    buffer = io.BytesIO()
    torch.onnx.export(model, (x,), buffer, opset_version=17, dynamo=False, input_names=["image"],
                      output_names=["local_map"], dynamic_axes={"image": {0: "batch"}})
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
    x3 = _input(3)
    (out,) = session.run(None, {"image": x3.numpy()})
    with torch.no_grad():
        reference = model.forward_features(x3).numpy()
    np.testing.assert_allclose(out, reference, rtol=1e-4, atol=1e-4 * np.abs(reference).max())
