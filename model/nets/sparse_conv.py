"""Sparse 3D convolutions (SECOND, Yan et al. 2018) in plain PyTorch ops, so they compile with torch.jit.script.

A sparse tensor holds the features of its active sites only. A convolution is a "rulebook": for each kernel
offset k, the pairs (input row, output row) of active sites it connects; then
    out[outputs_k] += in[inputs_k] @ W_k      for every offset k      (gather, GEMM, scatter-add: as spconv)
which is the cross-correlation of torch.nn.Conv3d evaluated at the output sites. Only connected pairs are
computed: a LiDAR site has few active neighbours among its 27, so this does a fraction of the work of one GEMM
over every output's 27 neighbours with zero rows for the inactive ones (this module's earlier form:
benchmarks/sparse.md). A submanifold kernel's centre connects every site to itself, so it is one GEMM without
gather or scatter. Training has its own backward (OffsetMatmul): the input gradient runs the same pairs the
other way, and nothing gathered is kept between the passes.
- SubMConv3d (submanifold): the output sites are the input sites; an output sees only active inputs.
- SparseConv3d (regular, with stride and padding): the output sites are every output whose receptive field
  holds an active input.
Sites have linear keys ((b * D + z) * H + y) * W + x: a submanifold layer looks its neighbours up in a dense
site -> row grid of the batch, a regular one solves each axis for its offsets and finds its output sites with
torch.unique over their keys. Weights use torch.nn.Conv3d's layout (C_out, C_in, k, k, k) over (z, y, x);
spconv 2.x stores (C_out, k, k, k, C_in), i.e. ours is spconv's weight.permute(0, 4, 1, 2, 3).
"""


import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from model.errors import VxpError


class SparseTensor(NamedTuple):
    features: Tensor  # K x C
    indices: Tensor  # K x 4 int64: batch, z, y, x
    spatial_shape: list[int]  # [D, H, W] of the grid (z, y, x)
    batch_size: int


class Rulebook(NamedTuple):
    inputs: list[Tensor]  # per kernel offset (z-major over (dz, dy, dx)): the input rows it connects (int64)
    outputs: list[Tensor]  # and the output row each of them feeds, the same length; an output appears at most once
    identity: int  # the offset that connects every site to itself (a submanifold kernel's centre; its lists are
    #                empty, as a GEMM without gather or scatter does it), -1 for none
    out_indices: Tensor  # K_out x 4 output sites
    out_shape: list[int]


def with_features(x: SparseTensor, features: Tensor) -> SparseTensor:
    """The same sites with new features (e.g. after BatchNorm or ReLU)."""
    return SparseTensor(features, x.indices, x.spatial_shape, x.batch_size)


def site_keys(indices: Tensor, spatial_shape: list[int]) -> Tensor:
    """Linear int64 key of each (batch, z, y, x) site."""
    return _keys(indices[:, 0], indices[:, 1:], spatial_shape)


def sites_from_keys(keys: Tensor, spatial_shape: list[int]) -> Tensor:
    d, h, w = spatial_shape[0], spatial_shape[1], spatial_shape[2]
    return torch.stack([keys // (d * h * w), (keys // (h * w)) % d, (keys // w) % h, keys % w], dim=1)


def kernel_offsets(kernel_size: int, device: torch.device) -> Tensor:
    """k^3 x 3 offsets (dz, dy, dx) in 0..k-1, in the row-major order of a (k, k, k) weight."""
    r = torch.arange(kernel_size, device=device)
    return torch.stack(torch.meshgrid([r, r, r], indexing="ij"), dim=-1).reshape(-1, 3)


def submanifold_rulebook(indices: Tensor, spatial_shape: list[int], kernel_size: int,
                         lookup_cells: int = 1 << 24) -> Rulebook:
    """Pairs of a submanifold convolution (output sites = input sites), all offsets at once.

    Rows are looked up in a dense grid of the batch (site -> row, -1 where inactive): one random read per
    neighbour instead of a binary search (searchsorted costs more than the whole lookup: benchmarks/training.md).
    The grid is padded by k // 2 on every side, so a site's neighbour at offset d is at cell(site) + cell(d) and
    one outside the grid lands in the padding. Batches whose grid would exceed `lookup_cells` (int32: 64 MB) go in
    chunks of whole batch elements.
    """
    n = indices.size(0)
    r = kernel_size // 2
    volume = kernel_size * kernel_size * kernel_size
    centre = volume // 2
    padded = [s + 2 * r for s in spatial_shape]
    cells_per_batch = padded[0] * padded[1] * padded[2]
    cells = _keys(indices[:, 0], indices[:, 1:] + r, padded)
    offsets = kernel_offsets(kernel_size, indices.device) - r  # k^3 x 3
    delta = (offsets[:, 0] * padded[1] + offsets[:, 1]) * padded[2] + offsets[:, 2]  # cell step of each offset
    delta = torch.cat([delta[:centre], delta[centre + 1:]]).unsqueeze(1)  # the centre is the identity
    per_chunk = max(1, lookup_cells // cells_per_batch)
    batches = int(indices[:, 0].max()) + 1 if n > 0 else 0
    if batches <= per_chunk:  # the whole batch in one grid (the usual case)
        grid = torch.full((max(batches, 1) * cells_per_batch,), -1, dtype=torch.int32, device=indices.device)
        grid.index_copy_(0, cells, torch.arange(n, dtype=torch.int32, device=indices.device))
        # (k^3 - 1) x N: neighbour row per offset, -1 where inactive (index_select: faster than advanced indexing)
        found = grid.index_select(0, (delta + cells.unsqueeze(0)).view(-1)).view(volume - 1, n)
    else:
        found = torch.empty((volume - 1, n), dtype=torch.int32, device=indices.device)
        for first in range(0, batches, per_chunk):
            count = min(per_chunk, batches - first)
            rows = ((indices[:, 0] >= first) & (indices[:, 0] < first + count)).nonzero().squeeze(1)
            local = cells[rows] - first * cells_per_batch
            grid = torch.full((count * cells_per_batch,), -1, dtype=torch.int32, device=indices.device)
            grid.index_copy_(0, local, rows.to(torch.int32))
            found[:, rows] = grid.index_select(0, (delta + local.unsqueeze(0)).view(-1)).view(volume - 1, -1)
    connected = found >= 0
    counts = connected.sum(1)
    counts = torch.cat([counts[:centre], counts.new_zeros(1), counts[centre:]])  # the identity's lists are empty
    flat = connected.view(-1).nonzero().squeeze(1)  # offset-major: each offset's pairs by output row
    return _pairs(found.view(-1).index_select(0, flat).long(), flat % max(n, 1), counts, indices, spatial_shape,
                  centre)


def _pairs(inputs: Tensor, outputs: Tensor, counts: Tensor, out_indices: Tensor, out_shape: list[int], identity: int
           ) -> Rulebook:
    """A Rulebook from the connected (input row, output row) pairs, by offset, and each offset's count."""
    sizes: list[int] = counts.tolist()
    return Rulebook(list(torch.split(inputs, sizes)), list(torch.split(outputs, sizes)), identity, out_indices,
                    out_shape)


def _keys(batch: Tensor, zyx: Tensor, spatial_shape: list[int]) -> Tensor:
    """site_keys of a batch vector (N) and sites (N x 3)."""
    return ((batch * spatial_shape[0] + zyx[:, 0]) * spatial_shape[1] + zyx[:, 1]) * spatial_shape[2] + zyx[:, 2]


def sparse_conv_output_shape(spatial_shape: list[int], kernel_size: int, stride: int, padding: int) -> list[int]:
    return [(s + 2 * padding - kernel_size) // stride + 1 for s in spatial_shape]


def sparse_conv_rulebook(indices: Tensor, spatial_shape: list[int], kernel_size: int, stride: int, padding: int,
                         lookup_cells: int = 1 << 24) -> Rulebook:
    """Pairs of a regular sparse convolution; output sites sorted by (batch, z, y, x).

    Input i and output o are connected by offset k when o * stride - padding + k = i on every axis. The axes are
    independent, so each is solved for its k offsets (N x k) and the k^3 combinations are formed by broadcasting.
    The output sites are the distinct keys of the connections, found in a dense grid of the output batch when it
    has at most `lookup_cells` cells (cheaper than a sort: benchmarks/sparse.md), else by a sort.
    """
    out_shape = sparse_conv_output_shape(spatial_shape, kernel_size, stride, padding)
    if min(out_shape) < 1:
        raise VxpError(f"sparse conv: grid {spatial_shape} is too small for kernel {kernel_size}, padding {padding}")
    n, k = indices.size(0), kernel_size
    r = torch.arange(k, device=indices.device)
    outs: list[Tensor] = []
    valids: list[Tensor] = []
    for axis in range(3):
        numerator = indices[:, axis + 1].unsqueeze(0) + padding - r.unsqueeze(1)  # k x N
        out = torch.div(numerator, stride, rounding_mode="floor")
        outs.append(out)
        valids.append((numerator % stride == 0) & (out >= 0) & (out < out_shape[axis]))
    # k^3 x N, offset-major (dz, dy, dx), as the weight's offsets
    connected = (valids[0].view(k, 1, 1, n) & valids[1].view(1, k, 1, n)
                 & valids[2].view(1, 1, k, n)).reshape(k * k * k, n)
    keys = ((((indices[:, 0].view(1, 1, 1, n) * out_shape[0] + outs[0].view(k, 1, 1, n)) * out_shape[1]
              + outs[1].view(1, k, 1, n)) * out_shape[2]) + outs[2].view(1, 1, k, n)).reshape(k * k * k, n)
    batches = int(indices[:, 0].max()) + 1 if n > 0 else 0
    flat = connected.view(-1).nonzero().squeeze(1)  # offset-major: each offset's pairs by input row
    out_keys, outputs = _unique_keys(keys.view(-1).index_select(0, flat), batches, out_shape, lookup_cells)
    return _pairs(flat % max(n, 1), outputs, connected.sum(1), sites_from_keys(out_keys, out_shape), out_shape, -1)


def _unique_keys(keys: Tensor, batches: int, out_shape: list[int], lookup_cells: int) -> tuple[Tensor, Tensor]:
    """(sorted distinct keys, index of each key among them), as torch.unique(keys, sorted, return_inverse)."""
    cells = batches * out_shape[0] * out_shape[1] * out_shape[2]
    if cells > lookup_cells:
        unique, inverse = torch.unique(keys, sorted=True, return_inverse=True)
        return unique, inverse
    active = torch.zeros((cells,), dtype=torch.bool, device=keys.device)
    active[keys] = True
    unique = active.nonzero().squeeze(1)
    row = torch.empty((cells,), dtype=torch.long, device=keys.device)
    row.index_copy_(0, unique, torch.arange(unique.numel(), device=keys.device))
    return unique, row.index_select(0, keys)


def offset_matmul(source: Tensor, weight: Tensor, reads: list[Tensor], writes: list[Tensor], identity: int,
                  rows: int) -> Tensor:
    """out[writes[k]] += source[reads[k]] @ weight[k] for every offset k (weight: k^3 x C_in x C_out), plus
    source @ weight[identity] when an offset maps every row onto itself; out has `rows` rows."""
    # .to: under autocast the sums stay in the input's precision
    out = (source @ weight[identity]).to(source.dtype) if identity >= 0 else source.new_zeros((rows, weight.size(2)))
    for k in range(len(reads)):
        if reads[k].numel() > 0:
            out.index_add_(0, writes[k], (source.index_select(0, reads[k]) @ weight[k]).to(out.dtype))
    return out


class OffsetMatmul(torch.autograd.Function):
    """offset_matmul with its backward of the same form: the input gradient runs the pairs the other way (outputs
    read, inputs written) with each offset's weight transposed; the weight gradient of offset k is the gathered
    inputs' transpose times the same gathered output gradient. Nothing gathered is kept between the passes."""

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, rulebook: Rulebook) -> Tensor:  # weight: k^3 x C_in x C_out
        ctx.save_for_backward(features, weight)
        ctx.rulebook = rulebook
        # The backward runs under the forward's autocast, on whichever device the features are (what
        # torch.amp.custom_fwd / custom_bwd do for one fixed device type).
        ctx.device_type = features.device.type
        ctx.autocast = torch.is_autocast_enabled(ctx.device_type), torch.get_autocast_dtype(ctx.device_type)
        return offset_matmul(features, weight, rulebook.inputs, rulebook.outputs, rulebook.identity,
                             rulebook.out_indices.size(0))

    @staticmethod
    def backward(ctx, grad: Tensor):
        enabled, dtype = ctx.autocast
        # under autocast, the GEMMs in low precision
        with torch.autocast(ctx.device_type, dtype=dtype, enabled=enabled):
            return OffsetMatmul._backward(ctx, grad)

    @staticmethod
    def _backward(ctx, grad: Tensor):
        features, weight = ctx.saved_tensors
        rulebook: Rulebook = ctx.rulebook
        want_features, want_weight = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_features = grad_weight = None
        if want_weight:
            grad_weight = weight.new_zeros(weight.shape)
        if want_features:  # d in[inputs_k] += d out[outputs_k] @ W_k^T, the identity as one GEMM
            if rulebook.identity >= 0:
                grad_features = (grad @ weight[rulebook.identity].t()).to(features.dtype)
            else:
                grad_features = features.new_zeros(features.shape)
        if want_weight and rulebook.identity >= 0:
            grad_weight[rulebook.identity] = features.t() @ grad
        for k in range(len(rulebook.inputs)):  # autograd asks for at least one of the two
            if rulebook.inputs[k].numel() == 0:
                continue
            grad_out = grad.index_select(0, rulebook.outputs[k])  # gathered once for both gradients
            if want_features:
                grad_features.index_add_(0, rulebook.inputs[k], (grad_out @ weight[k].t()).to(features.dtype))
            if want_weight:
                grad_weight[k] = features.index_select(0, rulebook.inputs[k]).t() @ grad_out
        return grad_features, grad_weight, None


@torch.jit.unused
def _offset_matmul_with_backward(features: Tensor, weight: Tensor, rulebook: Rulebook) -> Tensor:
    return OffsetMatmul.apply(features, weight, rulebook)


def apply_rulebook(features: Tensor, weight: Tensor, bias: Tensor | None, rulebook: Rulebook) -> Tensor:
    """Per kernel offset: gather the paired inputs -> GEMM with the offset's weight -> add into the paired outputs.
    weight: C_out x C_in x k x k x k."""
    per_offset = weight.permute(2, 3, 4, 1, 0).reshape(-1, weight.size(1), weight.size(0))  # k^3 x C_in x C_out
    if torch.jit.is_scripting():  # TorchScript has no custom autograd; the exported encoder only runs forward
        out = offset_matmul(features, per_offset, rulebook.inputs, rulebook.outputs, rulebook.identity,
                            rulebook.out_indices.size(0))
    else:
        out = _offset_matmul_with_backward(features, per_offset, rulebook)
    if bias is not None:
        out = out + bias
    return out


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool):
        super().__init__()
        if in_channels < 1 or out_channels < 1 or kernel_size < 1:
            raise VxpError("sparse conv: channels and kernel size must be positive,"
                           f" got {in_channels}, {out_channels}, {kernel_size}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        # torch.nn.Conv3d's initialisation, so a sparse layer starts like its dense counterpart.
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            bound = 1.0 / math.sqrt(in_channels * kernel_size**3)
            nn.init.uniform_(self.bias, -bound, bound)

    def _check(self, x: SparseTensor) -> None:
        if x.features.dim() != 2 or x.features.size(1) != self.in_channels:
            raise VxpError(f"sparse conv: expected K x {self.in_channels} features, got {list(x.features.shape)}")
        if x.indices.dim() != 2 or x.indices.size(1) != 4 or x.indices.size(0) != x.features.size(0):
            raise VxpError("sparse conv: indices must be K x 4 (batch, z, y, x), one row per feature row")

    def _convolve(self, x: SparseTensor, rulebook: Rulebook) -> SparseTensor:
        features = apply_rulebook(x.features, self.weight, self.bias, rulebook)
        return SparseTensor(features, rulebook.out_indices, rulebook.out_shape, x.batch_size)


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse convolution: output sites = input sites (odd kernel, implicit padding k // 2)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True):
        if kernel_size % 2 != 1:
            raise VxpError(f"SubMConv3d: kernel size must be odd, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias)

    def rulebook(self, x: SparseTensor) -> Rulebook:
        return submanifold_rulebook(x.indices, x.spatial_shape, self.kernel_size)

    def forward(self, x: SparseTensor, rulebook: Rulebook | None = None) -> SparseTensor:
        """rulebook: one computed earlier for the same sites (layers on one grid share it), else built here."""
        self._check(x)
        return self._convolve(x, self.rulebook(x) if rulebook is None else rulebook)


class SparseConv3d(_SparseConvBase):
    """Regular sparse convolution with stride and padding; output grid floor((S + 2p - k) / s) + 1."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, padding: int = 1,
                 bias: bool = True):
        if stride < 1 or padding < 0:
            raise VxpError(f"SparseConv3d: stride must be >= 1 and padding >= 0, got {stride}, {padding}")
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = stride
        self.padding = padding

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        return self._convolve(x, sparse_conv_rulebook(x.indices, x.spatial_shape, self.kernel_size, self.stride,
                                                      self.padding))


def densify(x: SparseTensor) -> Tensor:
    """B x C x D x H x W dense grid, zeros at inactive sites."""
    d, h, w = x.spatial_shape[0], x.spatial_shape[1], x.spatial_shape[2]
    dense = x.features.new_zeros((x.batch_size * d * h * w, x.features.size(1)))
    dense = dense.index_copy(0, site_keys(x.indices, x.spatial_shape), x.features)
    return dense.reshape(x.batch_size, d, h, w, -1).permute(0, 4, 1, 2, 3)
