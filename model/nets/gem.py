"""Generalized-mean (GeM) pooling, Radenovic et al. 2018: f = (1/|X| sum_x x^p)^(1/p), p learnable.

p = 1 is average pooling and p -> inf approaches max pooling; VXP starts at p = 3 and learns it. Inputs are
clamped at eps first because x^p is undefined for negative x and its gradient explodes at 0.
Used by the image head (over the dense local map) and by stage 3 (over the projected voxels of each cloud).
Both entry points compile with torch.jit.script (the voxel branch is exported as TorchScript).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class GeM(nn.Module):
    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.full((1,), float(p)))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        """x: B x D x H x W -> B x D."""
        return x.clamp(min=self.eps).pow(self.p).mean(dim=(-2, -1)).pow(1.0 / self.p)

    @torch.jit.export
    def pool_segments(self, x: Tensor, segment: Tensor, num_segments: int) -> Tensor:
        """GeM over variable-size sets: x K x D, segment K (int64 set index in [0, num_segments)) -> num_segments x D.

        An empty set pools to zeros (a cloud with no voxel inside the image has no evidence).
        """
        if x.dim() != 2 or segment.dim() != 1 or segment.size(0) != x.size(0):
            raise ValueError("pool_segments expects x K x D and segment K")
        counts = torch.bincount(segment, minlength=num_segments).to(x.dtype).unsqueeze(1)  # fails on negatives
        if counts.size(0) != num_segments:
            raise ValueError("pool_segments: a segment index is >= num_segments")
        powered = x.clamp(min=self.eps).pow(self.p)
        sums = torch.zeros(num_segments, x.size(1), dtype=x.dtype, device=x.device).index_add_(0, segment, powered)
        present = counts > 0
        # The mean of an empty set is replaced by 1 before the root so neither the value nor the gradient
        # (d/dm m^(1/p) is infinite at m = 0) sees 0 / 0; the result is then masked to zero.
        mean = torch.where(present, sums / counts.clamp(min=1.0), torch.ones_like(sums))
        return torch.where(present, mean.pow(1.0 / self.p), torch.zeros_like(sums))

    def extra_repr(self) -> str:
        return f"p={self.p.item():.4f}, eps={self.eps}"
