"""Vision Transformer with the module and parameter names of the official DINO release (Caron et al. 2021).

VXP's image teacher is DINO ViT-S/8 (patch 8, dim 384, depth 12, 6 heads). Keeping DINO's names
(`cls_token`, `pos_embed`, `patch_embed.proj`, `blocks.N.{norm1,attn.qkv,attn.proj,norm2,mlp.fc1,mlp.fc2}`,
`norm`) lets `dino_deitsmall8_pretrain.pth` load strictly from a local file. Attention uses
`scaled_dot_product_attention`, which TorchScript, tracing and the ONNX exporter (opset 17) all handle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.errors import VxpError
from model.nets.backbone import load_state_dict_strictly, read_checkpoint

# Wrappers around the state dict in common checkpoint layouts (DINO's training checkpoints use "teacher").
_WRAPPER_KEYS = ("state_dict", "model", "teacher")


def _pair(size: int | tuple[int, int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


class PatchEmbed(nn.Module):
    """Non-overlapping patch_size x patch_size patches -> embed_dim tokens (one strided conv)."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # B x N x D, patches in row-major (h, w) order


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qkv_bias: bool):
        super().__init__()
        if dim % num_heads != 0:
            raise VxpError(f"ViT: embed_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # softmax(q k^T / sqrt(d_head)) v
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, qkv_bias: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads, qkv_bias)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def interpolate_pos_embed(pos_embed: Tensor, grid: tuple[int, int], new_grid: tuple[int, int]) -> Tensor:
    """1 x (1 + gh*gw) x D -> 1 x (1 + h*w) x D: bicubic over the patch grid, the CLS embedding kept as is."""
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
    d = patch_pos.shape[-1]
    patch_pos = patch_pos.reshape(1, grid[0], grid[1], d).permute(0, 3, 1, 2)
    patch_pos = F.interpolate(patch_pos, size=[new_grid[0], new_grid[1]], mode="bicubic", align_corners=False)
    return torch.cat([cls_pos, patch_pos.permute(0, 2, 3, 1).reshape(1, new_grid[0] * new_grid[1], d)], dim=1)


class VisionTransformer(nn.Module):
    def __init__(
        self,
        img_size: int | tuple[int, int] = 224,
        patch_size: int = 16,
        in_chans: int = 3,
        embed_dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
    ):
        super().__init__()
        height, width = _pair(img_size)
        if height % patch_size or width % patch_size:
            raise VxpError(f"ViT: image size {height}x{width} is not a multiple of the patch size {patch_size}")
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.grid_h, self.grid_w = height // patch_size, width // patch_size
        self.patch_embed = PatchEmbed(patch_size, in_chans, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid_h * self.grid_w, embed_dim))
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio, qkv_bias) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self._init_weights()

    def _init_weights(self) -> None:
        # DINO's initialisation: truncated normal (std 0.02) for tokens and linear layers, unit LayerNorms.
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @property
    def stride(self) -> int:
        """Input pixels per local-map cell."""
        return self.patch_size

    def _pos_embed_for(self, h: int, w: int) -> Tensor:
        if h == self.grid_h and w == self.grid_w:
            return self.pos_embed
        return interpolate_pos_embed(self.pos_embed, (self.grid_h, self.grid_w), (h, w))

    def _tokens(self, x: Tensor) -> tuple[Tensor, int, int]:
        """All blocks applied; returns B x (1 + h*w) x D before the final norm, and the patch grid h, w."""
        if x.dim() != 4 or x.size(2) % self.patch_size != 0 or x.size(3) % self.patch_size != 0:
            raise ValueError("ViT input must be B x C x H x W with H and W multiples of the patch size")
        h, w = x.size(2) // self.patch_size, x.size(3) // self.patch_size
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(tokens.size(0), -1, -1), tokens], dim=1)
        tokens = tokens + self._pos_embed_for(h, w)
        for block in self.blocks:
            tokens = block(tokens)
        return tokens, h, w

    @torch.jit.export
    def forward_features(self, x: Tensor) -> Tensor:
        """B x 3 x H x W -> B x D x H/p x W/p: VXP's local map, the last block's patch tokens without the final norm."""
        tokens, h, w = self._tokens(x)
        return tokens[:, 1:].transpose(1, 2).reshape(tokens.size(0), self.embed_dim, h, w)

    def forward(self, x: Tensor) -> Tensor:
        """B x 3 x H x W -> B x D: DINO's normalised CLS embedding (for completeness; VXP uses forward_features)."""
        tokens, _, _ = self._tokens(x)
        return self.norm(tokens)[:, 0]


def vit_small(patch_size: int = 8, img_size: int | tuple[int, int] = 224) -> VisionTransformer:
    """DINO ViT-S: dim 384, depth 12, 6 heads, MLP ratio 4, qkv bias (ViT-S/8 with the defaults)."""
    return VisionTransformer(img_size=img_size, patch_size=patch_size, embed_dim=384, depth=12, num_heads=6)


def _unwrap(checkpoint: object, path: Path) -> dict[str, Tensor]:
    state = checkpoint
    for key in _WRAPPER_KEYS:
        if isinstance(state, Mapping) and isinstance(state.get(key), Mapping):
            state = state[key]
            break
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise VxpError(f"{path}: not a state dict of tensors (nor one under {', '.join(_WRAPPER_KEYS)})")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    # In DINO's training checkpoints "backbone." marks the ViT; the rest (the projection "head.") is not ours.
    if any(k.startswith("backbone.") for k in state):
        state = {k.removeprefix("backbone."): v for k, v in state.items() if k.startswith("backbone.")}
    return state


def _square_grid(num_patches: int) -> tuple[int, int] | None:
    side = math.isqrt(num_patches)
    return (side, side) if side * side == num_patches else None


def load_dino_checkpoint(model: VisionTransformer, path: str | Path) -> None:
    """Strictly load a DINO ViT checkpoint from a local file, resizing pos_embed to the model's patch grid.

    Accepts a plain state dict or one wrapped under "state_dict", "model" or "teacher"; a "module." prefix is
    stripped, and when keys carry a "backbone." prefix only those are kept (stripped). DINO's pos_embed is a
    square grid (28 x 28 for ViT-S/8 at 224); another grid is resized, any other mismatch is an error.
    """
    path = Path(path)
    state = _unwrap(read_checkpoint(path, "DINO"), path)
    pos = state.get("pos_embed")
    if pos is not None and pos.dim() == 3 and pos.shape[2] == model.embed_dim and pos.shape != model.pos_embed.shape:
        grid = _square_grid(pos.shape[1] - 1)
        if grid is not None:
            state["pos_embed"] = interpolate_pos_embed(pos.float(), grid, (model.grid_h, model.grid_w))
    load_state_dict_strictly(model, state, str(path))
