"""Sparse 3D convolutions (SECOND, Yan et al. 2018) in plain PyTorch ops, so they compile with torch.jit.script.

A sparse tensor holds the features of its active sites only. A convolution is a "rulebook": a neighbour table
that gives, for every output site and kernel offset, the input row it reads (or a zero row when that neighbour
is inactive); then
    out = gather(in, table).reshape(K_out, k^3 * C_in) @ W.reshape(k^3 * C_in, C_out)      (gather, then GEMM)
which is the cross-correlation of torch.nn.Conv3d evaluated at the output sites, as spconv computes it. One
GEMM over all offsets instead of a gather-matmul-scatter per offset is what makes this usable on a CPU (against
27 index_add_ calls: benchmarks/training.md).
The gather and GEMM run in blocks of output rows, so that a block's gathered rows are still in cache when the
GEMM reads them (one K_out x k^3 C_in gather is hundreds of MB at 30k sites), and training has its own backward
(GatherMatmul): the input gradient is the same gather-GEMM over the transposed rulebook (input row, offset ->
the output that reads it) instead of a wide GEMM and a scatter-add, and nothing gathered is kept for it. A
submanifold rulebook is its own transpose with the offsets mirrored, so its backward needs no second table.
- SubMConv3d (submanifold): the output sites are the input sites; an output sees only active inputs.
- SparseConv3d (regular, with stride and padding): the output sites are every output whose receptive field
  holds an active input.
Sites have linear keys ((b * D + z) * H + y) * W + x: a submanifold layer looks its neighbours up in a dense
site -> row grid of the batch, a regular one solves each axis for its offsets and finds its output sites with
torch.unique over their keys. Weights use torch.nn.Conv3d's layout (C_out, C_in, k, k, k) over (z, y, x);
spconv 2.x stores (C_out, k, k, k, C_in), i.e. ours is spconv's weight.permute(0, 4, 1, 2, 3).
"""


import math
from typing import List, NamedTuple, Optional

import torch
from torch import Tensor, nn

from model.errors import VxpError


class SparseTensor(NamedTuple):
    features: Tensor  # K x C
    indices: Tensor  # K x 4 int64: batch, z, y, x
    spatial_shape: List[int]  # [D, H, W] of the grid (z, y, x)
    batch_size: int


class Rulebook(NamedTuple):
    table: Tensor  # K_out x k^3 int64: input row per output site and kernel offset (z-major over (dz, dy, dx));
    #                K_in (one past the last input row) where that neighbour is inactive
    out_indices: Tensor  # K_out x 4 output sites
    out_shape: List[int]
    symmetric: bool  # submanifold: table[o, k] = i exactly when table[i, k^3 - 1 - k] = o (the mirrored offset)


def with_features(x: SparseTensor, features: Tensor) -> SparseTensor:
    """The same sites with new features (e.g. after BatchNorm or ReLU)."""
    return SparseTensor(features, x.indices, x.spatial_shape, x.batch_size)


def site_keys(indices: Tensor, spatial_shape: List[int]) -> Tensor:
    """Linear int64 key of each (batch, z, y, x) site."""
    return _keys(indices[:, 0], indices[:, 1:], spatial_shape)


def sites_from_keys(keys: Tensor, spatial_shape: List[int]) -> Tensor:
    d, h, w = spatial_shape[0], spatial_shape[1], spatial_shape[2]
    return torch.stack([keys // (d * h * w), (keys // (h * w)) % d, (keys // w) % h, keys % w], dim=1)


def kernel_offsets(kernel_size: int, device: torch.device) -> Tensor:
    """k^3 x 3 offsets (dz, dy, dx) in 0..k-1, in the row-major order of a (k, k, k) weight."""
    r = torch.arange(kernel_size, device=device)
    return torch.stack(torch.meshgrid([r, r, r], indexing="ij"), dim=-1).reshape(-1, 3)


def submanifold_rulebook(indices: Tensor, spatial_shape: List[int], kernel_size: int, lookup_cells: int = 1 << 24) -> Rulebook:
    """Neighbour table of a submanifold convolution (output sites = input sites), all offsets at once.

    Rows are looked up in a dense grid of the batch (site -> row, -1 where inactive): one random read per
    neighbour instead of a binary search (searchsorted costs more than the whole lookup: benchmarks/training.md).
    The grid is padded by k // 2 on every side, so a site's neighbour at offset d is at cell(site) + cell(d) and
    one outside the grid lands in the padding. Batches whose grid would exceed `lookup_cells` (int32: 64 MB) go in
    chunks of whole batch elements.
    """
    n = indices.size(0)
    r = kernel_size // 2
    padded = [s + 2 * r for s in spatial_shape]
    volume = padded[0] * padded[1] * padded[2]
    table = torch.full((n, kernel_size * kernel_size * kernel_size), n, dtype=torch.long, device=indices.device)
    if n == 0:
        return Rulebook(table, indices, spatial_shape, True)
    cells = _keys(indices[:, 0], indices[:, 1:] + r, padded)
    offsets = kernel_offsets(kernel_size, indices.device) - r  # k^3 x 3
    delta = (offsets[:, 0] * padded[1] + offsets[:, 1]) * padded[2] + offsets[:, 2]  # cell step of each offset
    per_chunk = max(1, lookup_cells // volume)
    batches = int(indices[:, 0].max()) + 1
    for first in range(0, batches, per_chunk):
        count = min(per_chunk, batches - first)
        rows = ((indices[:, 0] >= first) & (indices[:, 0] < first + count)).nonzero().squeeze(1)
        local = cells[rows] - first * volume
        grid = torch.full((count * volume,), -1, dtype=torch.int32, device=indices.device)
        grid[local] = rows.to(torch.int32)
        found = grid[local.unsqueeze(1) + delta.unsqueeze(0)].long()
        table[rows] = torch.where(found >= 0, found, torch.full_like(found, n))
    return Rulebook(table, indices, spatial_shape, True)


def _keys(batch: Tensor, zyx: Tensor, spatial_shape: List[int]) -> Tensor:
    """site_keys of a batch vector (N) and sites (N x 3)."""
    return ((batch * spatial_shape[0] + zyx[:, 0]) * spatial_shape[1] + zyx[:, 1]) * spatial_shape[2] + zyx[:, 2]


def sparse_conv_output_shape(spatial_shape: List[int], kernel_size: int, stride: int, padding: int) -> List[int]:
    return [(s + 2 * padding - kernel_size) // stride + 1 for s in spatial_shape]


def sparse_conv_rulebook(indices: Tensor, spatial_shape: List[int], kernel_size: int, stride: int, padding: int) -> Rulebook:
    """Neighbour table of a regular sparse convolution; output sites sorted by (batch, z, y, x).

    Input i and output o are connected by offset k when o * stride - padding + k = i on every axis. The axes are
    independent, so each is solved for its k offsets (N x k) and the k^3 combinations are formed by broadcasting.
    """
    out_shape = sparse_conv_output_shape(spatial_shape, kernel_size, stride, padding)
    if min(out_shape) < 1:
        raise VxpError(f"sparse conv: grid {spatial_shape} is too small for kernel {kernel_size}, padding {padding}")
    n, k = indices.size(0), kernel_size
    r = torch.arange(k, device=indices.device)
    outs: List[Tensor] = []
    valids: List[Tensor] = []
    for axis in range(3):
        numerator = indices[:, axis + 1].unsqueeze(1) + padding - r.unsqueeze(0)  # N x k
        out = torch.div(numerator, stride, rounding_mode="floor")
        outs.append(out)
        valids.append((numerator % stride == 0) & (out >= 0) & (out < out_shape[axis]))
    valid = (valids[0].view(n, k, 1, 1) & valids[1].view(n, 1, k, 1) & valids[2].view(n, 1, 1, k)).reshape(n, k * k * k)
    keys = ((((indices[:, 0].view(n, 1, 1, 1) * out_shape[0] + outs[0].view(n, k, 1, 1)) * out_shape[1]
              + outs[1].view(n, 1, k, 1)) * out_shape[2]) + outs[2].view(n, 1, 1, k)).reshape(n, k * k * k)
    rows, kernel = valid.nonzero().unbind(1)
    out_keys, inverse = torch.unique(keys[rows, kernel], sorted=True, return_inverse=True)
    # Each output reads at most one input per offset, so no entry is written twice.
    table = torch.full((out_keys.numel(), k * k * k), n, dtype=torch.long, device=indices.device)
    table[inverse, kernel] = rows
    return Rulebook(table, sites_from_keys(out_keys, out_shape), out_shape, False)


# A block's gather (1024 x 27 x 64 floats: 7 MB) is still in cache for its GEMM, which one gather over all output
# rows is not; larger blocks keep both threads' GEMMs wide (block sizes compared: benchmarks/training.md).
ROWS_PER_BLOCK = 1024


def gather_rows(source: Tensor, block: Tensor) -> Tensor:
    """len(block) x k^3 C: the source rows that each row of a rulebook block names, side by side."""
    return source.index_select(0, block.reshape(-1)).reshape(block.size(0), -1)


def gather_matmul(source: Tensor, table: Tensor, weight: Tensor, rows: int = ROWS_PER_BLOCK) -> Tensor:
    """out[o] = concat over k of source[table[o, k]], times weight (k^3 C_in x C_out), in blocks of output rows.
    source ends with a zero row, which the table names for inactive neighbours."""
    if table.size(0) == 0:
        return source.new_zeros((0, weight.size(1)))
    blocks: List[Tensor] = []
    for start in range(0, table.size(0), rows):
        blocks.append(gather_rows(source, table[start:start + rows]) @ weight)
    return torch.cat(blocks, dim=0)


def transposed_table(table: Tensor, rows_in: int) -> Tensor:
    """rows_in x k^3: for each input row and offset, the output that reads it (table.size(0) where none does).
    Each output reads at most one input per offset and, for any stride, each input is read by at most one output
    per offset, so the entry is unique."""
    rows_out, offsets = table.size(0), table.size(1)
    transposed = torch.full((rows_in + 1, offsets), rows_out, dtype=torch.long, device=table.device)
    outputs = torch.arange(rows_out, device=table.device).unsqueeze(1).expand(rows_out, offsets)
    transposed[table, torch.arange(offsets, device=table.device).expand(rows_out, offsets)] = outputs
    return transposed[:rows_in]  # row rows_in collected the inactive entries


def with_zero_row(features: Tensor) -> Tensor:
    return torch.cat([features, features.new_zeros((1, features.size(1)))], dim=0)


class GatherMatmul(torch.autograd.Function):
    """gather_matmul with a backward of the same form. Autograd's would multiply into a K_out x k^3 C_in gradient
    (a GEMM with inner size C_out, memory-bound and much slower than the forward's: benchmarks/training.md) and
    scatter-add it, and would keep the whole gathered matrix for the weight gradient."""

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, table: Tensor, symmetric: bool) -> Tensor:  # weight: k^3 C_in x C_out
        source = with_zero_row(features)
        ctx.save_for_backward(source, weight, table)  # the weight gradient gathers from the same padded rows
        ctx.symmetric = symmetric
        # The backward runs under the forward's autocast, on whichever device the features are (what
        # torch.amp.custom_fwd / custom_bwd do for one fixed device type).
        ctx.device_type = features.device.type
        ctx.autocast = torch.is_autocast_enabled(ctx.device_type), torch.get_autocast_dtype(ctx.device_type)
        # ROWS_PER_BLOCK read at call time (not gather_matmul's default, bound at import) so tests can vary it
        return gather_matmul(source, table, weight, ROWS_PER_BLOCK)

    @staticmethod
    def backward(ctx, grad: Tensor):
        enabled, dtype = ctx.autocast
        with torch.autocast(ctx.device_type, dtype=dtype, enabled=enabled):  # under autocast, the GEMMs in low precision
            return GatherMatmul._backward(ctx, grad)

    @staticmethod
    def _backward(ctx, grad: Tensor):
        source, weight, table = ctx.saved_tensors
        offsets, c_in, c_out = table.size(1), source.size(1), weight.size(1)
        grad_features = grad_weight = None
        if ctx.needs_input_grad[0]:
            # d in[i] = sum over k of W_k^T d out[o(i, k)]: weight regrouped to k^3 C_out x C_in
            per_offset = weight.reshape(offsets, c_in, c_out).transpose(1, 2)
            if ctx.symmetric:  # o(i, k) = table[i, mirrored k]: the same table with the offsets of W reversed
                per_offset, transposed = per_offset.flip(0), table
            else:
                transposed = transposed_table(table, source.size(0) - 1)
            grad_features = gather_matmul(with_zero_row(grad), transposed, per_offset.reshape(offsets * c_out, c_in), ROWS_PER_BLOCK)
        if ctx.needs_input_grad[1]:
            grad_weight = weight.new_zeros(weight.shape)
            for start in range(0, table.size(0), ROWS_PER_BLOCK):
                gathered = gather_rows(source, table[start:start + ROWS_PER_BLOCK])
                grad_weight += gathered.t() @ grad[start:start + ROWS_PER_BLOCK]  # summed in fp32 under autocast
        return grad_features, grad_weight, None, None


@torch.jit.unused
def _gather_matmul_with_backward(features: Tensor, weight: Tensor, table: Tensor, symmetric: bool) -> Tensor:
    return GatherMatmul.apply(features, weight, table, symmetric)


def apply_rulebook(features: Tensor, weight: Tensor, bias: Optional[Tensor], rulebook: Rulebook) -> Tensor:
    """Gather every output's k^3 neighbours (a zero row for inactive ones) -> matmul, in blocks of output rows.
    weight: C_out x C_in x k x k x k."""
    matrix = weight.permute(2, 3, 4, 1, 0).reshape(-1, weight.size(0))  # k^3 C_in x C_out, offsets z-major
    if torch.jit.is_scripting():  # TorchScript has no custom autograd; the exported encoder only runs forward
        out = gather_matmul(with_zero_row(features), rulebook.table, matrix)
    else:
        out = _gather_matmul_with_backward(features, matrix, rulebook.table, rulebook.symmetric)
    if bias is not None:
        out = out + bias
    return out


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool):
        super().__init__()
        if in_channels < 1 or out_channels < 1 or kernel_size < 1:
            raise VxpError(f"sparse conv: channels and kernel size must be positive, got {in_channels}, {out_channels}, {kernel_size}")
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

    def forward(self, x: SparseTensor, rulebook: Optional[Rulebook] = None) -> SparseTensor:
        """rulebook: one computed earlier for the same sites (layers on one grid share it), else built here."""
        self._check(x)
        return self._convolve(x, self.rulebook(x) if rulebook is None else rulebook)


class SparseConv3d(_SparseConvBase):
    """Regular sparse convolution with stride and padding; output grid floor((S + 2p - k) / s) + 1."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, padding: int = 1, bias: bool = True):
        if stride < 1 or padding < 0:
            raise VxpError(f"SparseConv3d: stride must be >= 1 and padding >= 0, got {stride}, {padding}")
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = stride
        self.padding = padding

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        return self._convolve(x, sparse_conv_rulebook(x.indices, x.spatial_shape, self.kernel_size, self.stride, self.padding))


def densify(x: SparseTensor) -> Tensor:
    """B x C x D x H x W dense grid, zeros at inactive sites."""
    d, h, w = x.spatial_shape[0], x.spatial_shape[1], x.spatial_shape[2]
    dense = x.features.new_zeros((x.batch_size * d * h * w, x.features.size(1)))
    dense = dense.index_copy(0, site_keys(x.indices, x.spatial_shape), x.features)
    return dense.reshape(x.batch_size, d, h, w, -1).permute(0, 4, 1, 2, 3)
