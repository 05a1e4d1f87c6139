import io

import numpy as np
import onnxruntime as ort
import pytest
import torch

from model.errors import VxpError
from model.nets.image_network import IMAGENET_MEAN, IMAGENET_STD, ImageNetwork, ImageNetworkConfig, build_image_network
from model.nets.mobilenet import IMAGENET_WEIGHTS, MobileNetV2Features
from model.train.run_config import new_run_config

# The from-scratch small ViT of the synthetic benchmark's `vit-image` variant, at the cpu preset's image size.
SMALL_VIT = ImageNetworkConfig(image_height=128, image_width=160, vit_patch_size=16, vit_embed_dim=192, vit_depth=6,
                               vit_num_heads=3)


def preset_image_network(name: str) -> ImageNetworkConfig:
    """The image network of a YAML preset (model/presets/NAME.yaml)."""
    return new_run_config("unused-dataset", name).image


def _tiny_cfg(**overrides) -> ImageNetworkConfig:
    values = {"image_height": 32, "image_width": 48, "vit_patch_size": 8, "vit_embed_dim": 32, "vit_depth": 2,
              "vit_num_heads": 2}
    values.update(overrides)
    return ImageNetworkConfig(**values)


@pytest.fixture(scope="module")
def paper_net() -> ImageNetwork:
    return build_image_network(preset_image_network("paper")).eval()


def test_paper_preset_is_vit_s8_at_224(paper_net):
    cfg = preset_image_network("paper")
    assert cfg == ImageNetworkConfig()  # the config's defaults are the paper's
    assert (cfg.backbone, cfg.image_height, cfg.image_width) == ("vit", 224, 224)
    assert (cfg.vit_patch_size, cfg.vit_embed_dim, cfg.vit_depth, cfg.vit_num_heads) == (8, 384, 12, 6)
    assert cfg.descriptor_dim == 256 and cfg.grid == (28, 28) and cfg.feature_dim == 384
    n_params = sum(p.numel() for p in paper_net.parameters())
    assert 21.7e6 < n_params < 21.8e6  # paper: 21.7M for the 2D network
    assert paper_net.head.in_features == 384 and paper_net.head.out_features == 256 and paper_net.head.bias is not None
    with torch.no_grad():
        local_map, descriptor = paper_net(torch.rand(1, 3, 224, 224))
    assert local_map.shape == (1, 384, 28, 28) and descriptor.shape == (1, 256)


@pytest.mark.parametrize(
    "cfg, channels, grid", [(SMALL_VIT, 192, (8, 10)), (preset_image_network("cpu"), 96, (8, 10))], ids=["vit", "cpu"]
)
def test_cpu_sized_image_networks(cfg, channels, grid):
    assert cfg.feature_dim == channels and cfg.grid == grid
    net = build_image_network(cfg).eval()
    with torch.no_grad():
        local_map, descriptor = net(torch.rand(2, 3, cfg.image_height, cfg.image_width))
    assert local_map.shape == (2, channels, *grid) and descriptor.shape == (2, 256)


def test_mobilenet_preset_loads_the_imagenet_weights():
    net = build_image_network(preset_image_network("cpu"))
    state = torch.load(IMAGENET_WEIGHTS, map_location="cpu", weights_only=False)
    assert torch.equal(net.backbone.features[0][0].weight, state["features.0.0.weight"])


def test_mobilenet_stride_16_config():
    cfg = ImageNetworkConfig(backbone="mobilenet", image_height=64, image_width=96, mobilenet_stride=16)
    net = build_image_network(cfg).eval()
    assert isinstance(net.backbone, MobileNetV2Features) and cfg.feature_dim == 96
    local_map, descriptor = net(torch.rand(1, 3, 64, 96))
    assert local_map.shape == (1, 96, 4, 6) and descriptor.shape == (1, 256)


def test_descriptor_is_linear_of_gem_and_not_l2_normalised():
    net = build_image_network(_tiny_cfg()).eval()
    torch.manual_seed(0)
    with torch.no_grad():
        net.head.weight.mul_(10.0)  # any normalisation would undo this scale
        local_map, descriptor = net(torch.rand(3, 3, 32, 48))
        torch.testing.assert_close(descriptor, net.head(net.gem(local_map)))
    norms = descriptor.norm(dim=1)
    assert not torch.allclose(norms, torch.ones(3), atol=1e-2)


def test_imagenet_normalisation_happens_inside():
    net = build_image_network(_tiny_cfg()).eval()
    image = torch.rand(2, 3, 32, 48)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        local_map, _ = net(image)
        torch.testing.assert_close(local_map, net.backbone.forward_features((image - mean) / std))
        assert not torch.allclose(local_map, net.backbone.forward_features(image))
    assert "mean" not in net.state_dict()  # a constant of the method, not a learned weight


def test_vit_local_map_is_last_block_output_without_final_norm():
    net = build_image_network(_tiny_cfg()).eval()
    captured = {}
    net.backbone.blocks[-1].register_forward_hook(lambda m, i, o: captured.setdefault("tokens", o))
    with torch.no_grad():
        local_map, _ = net(torch.rand(2, 3, 32, 48))
    tokens = captured["tokens"][:, 1:]  # CLS dropped
    torch.testing.assert_close(local_map, tokens.transpose(1, 2).reshape(2, 32, 4, 6))
    assert not torch.allclose(local_map, net.backbone.norm(tokens).transpose(1, 2).reshape(2, 32, 4, 6))


def test_whole_network_is_trainable_including_gem_p():
    net = build_image_network(_tiny_cfg())
    _, descriptor = net(torch.rand(2, 3, 32, 48))
    descriptor.pow(2).sum().backward()
    assert net.gem.p.grad is not None and net.gem.p.grad.abs().item() > 0
    assert net.backbone.patch_embed.proj.weight.grad.abs().sum() > 0  # the backbone is fine-tuned, not frozen


def test_paper_preset_accepts_a_dino_checkpoint(tmp_path, paper_net):
    state = {k: v + 0.5 for k, v in paper_net.backbone.state_dict().items()}  # DINO layout, distinct values
    path = tmp_path / "dino_deitsmall8_pretrain.pth"
    torch.save(state, path)
    net = build_image_network(new_run_config("unused-dataset", "paper", [f"image.pretrained={path}"]).image)
    assert all(torch.equal(v, state[k]) for k, v in net.backbone.state_dict().items())
    assert preset_image_network("paper").pretrained is None


def test_bad_configs_are_clear_errors():
    with pytest.raises(VxpError, match="backbone must be one of"):
        ImageNetworkConfig(backbone="resnet")
    with pytest.raises(VxpError, match="not a multiple of the vit stride 8"):
        ImageNetworkConfig(image_height=100)
    with pytest.raises(VxpError, match="mobilenet_stride must be one of"):
        ImageNetworkConfig(backbone="mobilenet", mobilenet_stride=4)
    with pytest.raises(VxpError, match="not found"):
        build_image_network(_tiny_cfg(pretrained="/nonexistent/dino.pth"))


def test_wrong_input_shape_is_rejected():
    with pytest.raises(ValueError, match="B x 3 x H x W"):
        build_image_network(_tiny_cfg())(torch.rand(3, 32, 48))


def test_config_round_trips_through_a_dict():
    assert ImageNetworkConfig(**SMALL_VIT.to_dict()) == SMALL_VIT


class _Descriptor(torch.nn.Module):
    def __init__(self, net: ImageNetwork):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image)[1]


@pytest.mark.parametrize("backbone", ["vit", "mobilenet"])
def test_exports_to_onnx_with_the_normalisation_in_the_graph(backbone):
    mobilenet = ImageNetworkConfig(backbone="mobilenet", image_height=32, image_width=48)
    cfg = _tiny_cfg() if backbone == "vit" else mobilenet
    net = build_image_network(cfg).eval()
    image = torch.rand(2, 3, 32, 48)
    buffer = io.BytesIO()
    # The wrapper must be in eval mode too: export restores the wrapper's mode onto every child afterwards.
    torch.onnx.export(_Descriptor(net).eval(), (image,), buffer, opset_version=17, dynamo=False,
                      input_names=["image"], output_names=["descriptor"], dynamic_axes={"image": {0: "batch"}})
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    batch = torch.rand(3, 3, 32, 48)
    (out,) = session.run(None, {"image": batch.numpy()})
    with torch.no_grad():
        assert not net.training
        np.testing.assert_allclose(out, net(batch)[1].numpy(), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(torch.jit.script(net)(batch)[1], net(batch)[1])


@pytest.mark.parametrize("backbone, stride, channels", [("vgg16", 16, 512), ("resnet50", 32, 2048)])
def test_the_baselines_backbones_set_the_local_map(backbone, stride, channels):
    cfg = ImageNetworkConfig(backbone=backbone, image_height=64, image_width=96)
    assert (cfg.stride, cfg.feature_dim, cfg.grid) == (stride, channels, (64 // stride, 96 // stride))
    local_map, descriptor = build_image_network(cfg).eval()(torch.rand(1, 3, 64, 96))
    assert local_map.shape == (1, channels, *cfg.grid) and descriptor.shape == (1, 256)


def test_liploc_style_head_averages_projects_and_normalises():
    torch.manual_seed(0)
    cfg = ImageNetworkConfig(backbone="mobilenet", image_height=32, image_width=48, pool="avg", head="projection",
                             normalize=True)
    net = build_image_network(cfg).eval()
    assert net.gem is None and not any(name.startswith("gem") for name in net.state_dict())
    image = torch.rand(2, 3, 32, 48)
    local_map, raw = net.embed(image)
    assert torch.allclose(raw, net.head(local_map.mean(dim=(2, 3))), atol=1e-6)  # average pooling, then the head
    _, descriptor = net(image)
    assert torch.allclose(descriptor, raw / raw.norm(dim=1, keepdim=True), atol=1e-6)
    with pytest.raises(VxpError, match="pool must be one of gem, avg"):
        ImageNetworkConfig(pool="max")
