import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model.data.format import load_image
from model.errors import VxpError
from model.nets.mobilenet import IMAGENET_WEIGHTS, MobileNetV2Features, load_imagenet_weights
from tests.paths import KITTI_OBJECT

KITTI_IMAGES = sorted((KITTI_OBJECT / "image_2").glob("*.png"))
IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _file_state() -> dict[str, torch.Tensor]:
    return torch.load(IMAGENET_WEIGHTS, map_location="cpu", weights_only=False)


def _kitti_batch(count: int) -> torch.Tensor:
    """Real KITTI frames resized to 128 x 416, ImageNet-normalised."""
    images = [torch.from_numpy(load_image(p).copy()).permute(2, 0, 1)[None].float() / 255 for p in KITTI_IMAGES[:count]]
    batch = torch.cat([F.interpolate(im, size=(128, 416), mode="bilinear", align_corners=False) for im in images])
    return (batch - IMAGENET_MEAN) / IMAGENET_STD


@pytest.mark.parametrize("stride, channels", [(8, 32), (16, 96)])
def test_shapes_and_strides(stride, channels):
    model = MobileNetV2Features(stride).eval()
    assert model.stride == stride and model.out_channels == channels
    out = model.forward_features(torch.rand(2, 3, 128, 160))
    assert out.shape == (2, channels, 128 // stride, 160 // stride)


def test_unsupported_stride_is_rejected():
    with pytest.raises(VxpError, match="stride must be one of"):
        MobileNetV2Features(32)


@pytest.mark.parametrize("stride, kept", [(8, 7), (16, 14)])
def test_real_weights_load_strictly(stride, kept):
    model = MobileNetV2Features(stride)
    load_imagenet_weights(model, IMAGENET_WEIGHTS)
    state = _file_state()
    ours = model.state_dict()
    assert set(ours) == {k for k in state if int(k.split(".")[1]) < kept}
    assert all(torch.equal(ours[k], state[k]) for k in ours)


def test_a_key_missing_from_the_weights_is_an_error(tmp_path):
    state = _file_state()
    del state["features.3.conv.4.running_var"]
    torch.save(state, tmp_path / "broken.pt")
    with pytest.raises(VxpError, match=r"missing keys: features\.3\.conv\.4\.running_var"):
        load_imagenet_weights(MobileNetV2Features(8), tmp_path / "broken.pt")
    with pytest.raises(VxpError, match="not found"):
        load_imagenet_weights(MobileNetV2Features(8), tmp_path / "absent.pt")


def test_real_image_gives_finite_structured_features_in_eval_mode():
    model = MobileNetV2Features(8)
    load_imagenet_weights(model, IMAGENET_WEIGHTS)
    model.eval()
    batch = _kitti_batch(2)
    with torch.no_grad():
        features = model.forward_features(batch)
        alone = model.forward_features(batch[:1])
        uniform = model.forward_features(torch.zeros(1, 3, 128, 416))  # the ImageNet-mean grey image
    assert features.shape == (2, 32, 16, 52)
    assert torch.isfinite(features).all()
    # Eval-mode BatchNorm: a frame's features do not depend on the rest of the batch.
    torch.testing.assert_close(features[:1], alone)
    # Non-trivial: most channels vary across the image, and the scene differs from a uniform image.
    spatial_std = features[0].flatten(1).std(dim=1)
    assert (spatial_std > 0.05 * features.abs().mean()).float().mean() > 0.9
    interior = (slice(None), slice(None), slice(2, -2), slice(2, -2))  # away from padding effects
    assert (features[:1][interior] - uniform[interior]).abs().mean() > 0.2 * features.abs().mean()
    # Different real frames give different maps.
    assert not np.allclose(features[0].numpy(), features[1].numpy(), atol=1e-2)


def test_imagenet_batchnorm_statistics_keep_real_image_activations_at_unit_scale():
    # The running statistics learnt on ImageNet normalise a real photo's activations to O(1) (measured: mean
    # |x| 0.65 on KITTI); the same architecture with fresh weights stays near 0.002, so this tells them apart.
    model = MobileNetV2Features(8)
    load_imagenet_weights(model, IMAGENET_WEIGHTS)
    model.eval()
    with torch.no_grad():
        features = model.forward_features(_kitti_batch(1))
    assert 0.1 < features.abs().mean().item() < 10.0


def test_scripts():
    model = MobileNetV2Features(16).eval()
    x = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(torch.jit.script(model).forward_features(x), model.forward_features(x))
