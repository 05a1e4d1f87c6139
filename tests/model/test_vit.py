import io

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import Tensor, nn

from model.errors import VxpError
from model.nets.vit import VisionTransformer, interpolate_pos_embed, load_dino_checkpoint, vit_small


def official_dino_vits8_shapes() -> dict[str, tuple[int, ...]]:
    """Key names and shapes of the official `dino_deitsmall8_pretrain.pth` (written out, not taken from our model)."""
    shapes: dict[str, tuple[int, ...]] = {
        "cls_token": (1, 1, 384),
        "pos_embed": (1, 785, 384),
        "patch_embed.proj.weight": (384, 3, 8, 8),
        "patch_embed.proj.bias": (384,),
    }
    for n in range(12):
        b = f"blocks.{n}."
        shapes.update({
            b + "norm1.weight": (384,), b + "norm1.bias": (384,),
            b + "attn.qkv.weight": (1152, 384), b + "attn.qkv.bias": (1152,),
            b + "attn.proj.weight": (384, 384), b + "attn.proj.bias": (384,),
            b + "norm2.weight": (384,), b + "norm2.bias": (384,),
            b + "mlp.fc1.weight": (1536, 384), b + "mlp.fc1.bias": (1536,),
            b + "mlp.fc2.weight": (384, 1536), b + "mlp.fc2.bias": (384,),
        })
    shapes.update({"norm.weight": (384,), "norm.bias": (384,)})
    return shapes


def _tiny(img_size=(32, 48)) -> VisionTransformer:
    return VisionTransformer(img_size=img_size, patch_size=8, embed_dim=32, depth=2, num_heads=2).eval()


@pytest.fixture(scope="module")
def vits8() -> VisionTransformer:
    """A ViT-S/8 with every parameter perturbed (DINO leaves some at their init), so equality tests can fail."""
    torch.manual_seed(123)
    model = vit_small().eval()
    with torch.no_grad():
        for value in model.parameters():
            value.add_(0.01 * torch.randn_like(value))
    return model


@pytest.fixture(scope="module")
def vits8_state(vits8) -> dict[str, Tensor]:
    """A checkpoint with the official key names and shapes."""
    return {k: v.clone() for k, v in vits8.state_dict().items()}


def test_vit_small_has_the_official_dino_names_and_shapes(vits8):
    model = vits8
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == official_dino_vits8_shapes()
    assert model.patch_size == 8 and model.embed_dim == 384 and len(model.blocks) == 12
    assert model.blocks[0].attn.num_heads == 6
    assert all(m.eps == 1e-6 for m in model.modules() if isinstance(m, nn.LayerNorm))
    assert isinstance(model.blocks[0].mlp.act, nn.GELU)
    n_params = sum(p.numel() for p in model.parameters())
    assert 21.6e6 < n_params < 21.7e6  # ViT-S/8: 21.67M (the paper's 21.7M adds the GeM + Linear head)


def test_forward_features_is_last_block_without_norm_cls_dropped():
    model = _tiny()
    captured = {}
    model.blocks[-1].register_forward_hook(lambda m, i, o: captured.setdefault("out", o))
    x = torch.rand(2, 3, 32, 48)
    local = model.forward_features(x)
    assert local.shape == (2, 32, 4, 6)
    tokens = captured["out"]
    # Patch token of grid cell (r, c) is token 1 + r * w + c.
    assert torch.equal(local[1, :, 2, 5], tokens[1, 1 + 2 * 6 + 5])
    torch.testing.assert_close(local.flatten(2).transpose(1, 2), tokens[:, 1:])
    # The final norm is not applied to the local map (it is to the CLS output of forward).
    torch.testing.assert_close(model(x), model.norm(tokens)[:, 0])


def test_attention_matches_the_explicit_softmax_formula():
    model = _tiny()
    attn = model.blocks[0].attn
    x = torch.randn(2, 5, 32)
    b, n, d = x.shape
    q, k, v = attn.qkv(x).reshape(b, n, 3, 2, 16).permute(2, 0, 3, 1, 4)
    weights = (q @ k.transpose(-2, -1) / 16 ** 0.5).softmax(-1)
    expected = attn.proj((weights @ v).transpose(1, 2).reshape(b, n, d))
    torch.testing.assert_close(attn(x), expected)


def test_pos_embed_interpolation_keeps_cls_and_is_identity_on_the_same_grid():
    pos = torch.randn(1, 1 + 4 * 6, 8)
    torch.testing.assert_close(interpolate_pos_embed(pos, (4, 6), (4, 6)), pos)
    resized = interpolate_pos_embed(pos, (4, 6), (7, 3))
    assert resized.shape == (1, 1 + 21, 8)
    assert torch.equal(resized[:, 0], pos[:, 0])
    constant = torch.cat([torch.zeros(1, 1, 8), torch.full((1, 24, 8), 2.5)], dim=1)
    torch.testing.assert_close(interpolate_pos_embed(constant, (4, 6), (9, 5))[:, 1:], torch.full((1, 45, 8), 2.5))


def test_row_major_grid_survives_interpolation():
    # A pos_embed varying only along rows must still vary only along rows after resizing a non-square grid.
    rows = torch.arange(4.0).repeat_interleave(6).view(1, 24, 1).expand(1, 24, 3)
    pos = torch.cat([torch.zeros(1, 1, 3), rows], dim=1)
    out = interpolate_pos_embed(pos, (4, 6), (8, 3))[0, 1:, 0].view(8, 3)
    assert torch.allclose(out, out[:, :1].expand(8, 3))
    assert out[-1, 0] > out[0, 0]


def test_other_input_sizes_use_the_interpolated_pos_embed():
    model = _tiny((32, 48))
    x = torch.rand(1, 3, 48, 32)  # non-square, transposed grid 6 x 4
    local = model.forward_features(x)
    assert local.shape == (1, 32, 6, 4)
    resized = _tiny((48, 32))
    state = model.state_dict()
    state["pos_embed"] = interpolate_pos_embed(model.pos_embed.detach(), (4, 6), (6, 4))
    resized.load_state_dict(state)
    torch.testing.assert_close(resized.forward_features(x), local)


def test_input_not_a_multiple_of_the_patch_is_rejected():
    with pytest.raises(ValueError, match="multiples of the patch size"):
        _tiny().forward_features(torch.rand(1, 3, 30, 48))
    with pytest.raises(VxpError, match="not a multiple of the patch size"):
        VisionTransformer(img_size=100, patch_size=8)


def test_load_official_layout_round_trip(tmp_path, vits8, vits8_state):
    path = tmp_path / "dino_deitsmall8_pretrain.pth"
    torch.save(vits8_state, path)
    torch.manual_seed(0)
    model = vit_small().eval()
    load_dino_checkpoint(model, path)
    for key, value in model.state_dict().items():
        assert torch.equal(value, vits8_state[key]), key
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(model.forward_features(x), vits8.forward_features(x), rtol=0, atol=0)


@pytest.mark.parametrize("wrapper, prefix", [("state_dict", "module."), ("model", ""), ("teacher", "backbone.")])
def test_load_wrapped_and_prefixed_checkpoints(tmp_path, wrapper, prefix):
    source = _tiny()
    state = {prefix + k: v + 1.0 for k, v in source.state_dict().items()}
    if prefix == "backbone.":
        state["head.mlp.0.weight"] = torch.zeros(3, 3)  # DINO's projection head sits beside the backbone
    path = tmp_path / "ckpt.pth"
    torch.save({wrapper: state, "epoch": 7}, path)
    model = _tiny()
    load_dino_checkpoint(model, path)
    for key, value in source.state_dict().items():
        assert torch.equal(model.state_dict()[key], value + 1.0), key


def test_load_interpolates_pos_embed_to_the_model_grid(tmp_path, vits8_state):
    path = tmp_path / "dino.pth"
    torch.save(vits8_state, path)
    model = vit_small(img_size=(64, 96))  # 8 x 12 grid instead of the checkpoint's 28 x 28
    load_dino_checkpoint(model, path)
    expected = interpolate_pos_embed(vits8_state["pos_embed"], (28, 28), (8, 12))
    assert model.pos_embed.shape == (1, 97, 384)
    torch.testing.assert_close(model.pos_embed.detach(), expected)
    assert torch.equal(model.pos_embed.detach()[:, 0], vits8_state["pos_embed"][:, 0])


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda s: s.pop("norm.weight"), "missing keys: norm.weight"),
        (lambda s: s.update({"head.weight": torch.zeros(2)}), "unexpected keys: head.weight"),
        (lambda s: s.update({"patch_embed.proj.weight": torch.zeros(32, 3, 16, 16)}),
         r"wrong shapes: patch_embed.proj.weight \(checkpoint \(32, 3, 16, 16\), model \(32, 3, 8, 8\)\)"),
    ],
)
def test_mismatches_raise_a_listing_error_and_leave_the_model_untouched(tmp_path, edit, message):
    state = {k: v + 1.0 for k, v in _tiny().state_dict().items()}
    edit(state)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    model = _tiny()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(VxpError, match=message):
        load_dino_checkpoint(model, path)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_missing_or_unreadable_file_is_a_clear_error(tmp_path):
    with pytest.raises(VxpError, match="not found"):
        load_dino_checkpoint(_tiny(), tmp_path / "absent.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(VxpError, match="cannot read checkpoint"):
        load_dino_checkpoint(_tiny(), junk)
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(VxpError, match="not a state dict"):
        load_dino_checkpoint(_tiny(), tmp_path / "list.pth")


class _LocalMap(nn.Module):
    def __init__(self, vit: VisionTransformer):
        super().__init__()
        self.vit = vit

    def forward(self, x: Tensor) -> Tensor:
        return self.vit.forward_features(x)


def test_scripts_traces_and_exports_to_onnx_opset17():
    model = _tiny()
    x = torch.rand(2, 3, 32, 48)
    with torch.no_grad():
        expected = model.forward_features(x)
        torch.testing.assert_close(torch.jit.script(model).forward_features(x), expected)
        torch.testing.assert_close(torch.jit.trace(_LocalMap(model), x)(x), expected)
    buffer = io.BytesIO()
    torch.onnx.export(_LocalMap(model).eval(), (x,), buffer, opset_version=17, dynamo=False,
                      input_names=["image"], output_names=["local_map"], dynamic_axes={"image": {0: "batch"}})
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    x3 = torch.rand(3, 3, 32, 48)
    (out,) = session.run(None, {"image": x3.numpy()})
    np.testing.assert_allclose(out, model.forward_features(x3).detach().numpy(), atol=1e-5)
