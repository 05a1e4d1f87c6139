"""The sparse convolutions of model/nets/sparse_conv.py run by spconv 2.x (`sparse_backend: spconv`).

SubMConv3d and SparseConv3d here subclass ours: the same constructor, parameters (weight C_out x C_in x k x k x k
in torch.nn.Conv3d's layout, bias) and initialisation, so a state_dict moves between the backends as it is and a
network trained with spconv exports through the torch backend's TorchScript path. Only forward differs: it
permutes our weight into spconv's (C_out, k, k, k, C_in) and hands it to spconv's convolution
(SparseConvolutionBase._conv_forward, what spconv's own modules call with their weight), so spconv holds no
parameter and the gradient reaches ours. Input and output are our SparseTensor; a submanifold layer returns its
input's sites in their order, as ours does, and a regular one spconv's output sites (ours sorts them).
The submanifold layers of a stage share spconv's indice pairs through an SpconvRulebook (spconv's indice_key),
as ours share a Rulebook. spconv is imported on first use; the torch backend needs nothing of it.
"""

import contextlib

import torch
from torch import nn

from model.errors import VxpError
from model.nets import sparse_conv
from model.nets.sparse_conv import SparseTensor

MISSING = "sparse_backend spconv: the spconv package is not installed; pip install spconv-cu12x (GPU) or spconv (CPU)"
INDICE_KEY = "subm"  # the key of a stage's submanifold pairs in spconv's indice_dict


def import_spconv():
    """spconv.pytorch, or a VxpError that says how to install it."""
    try:
        import spconv.pytorch as spconv
        from spconv.pytorch import ops
    except ImportError as err:
        raise VxpError(MISSING) from err
    if not torch.cuda.is_available():
        # spconv 2.3.8's CPU backward asks torch.cuda for the current stream (traveller59/spconv#366), which
        # raises without CUDA; no CPU path uses the stream.
        ops.get_current_stream = _no_stream
    return spconv


def _no_stream() -> int:
    return 0


def _spconv_convolution(in_channels: int, out_channels: int, kernel_size: int, stride: int, padding: int, subm: bool):
    """spconv's convolution settings (algorithm, shapes, indice_key) without its parameters."""
    import_spconv()
    from spconv.pytorch.conv import SparseConvolutionBase

    return SparseConvolutionBase(3, in_channels, out_channels, kernel_size, stride, padding, bias=False, subm=subm,
                                 indice_key=INDICE_KEY if subm else None)


class SpconvRulebook:
    """spconv's indice pairs for one set of sites, built by the first submanifold layer that runs on them and
    reused by the others of its stage. Holds the int32 indices spconv reads."""

    def __init__(self, x: SparseTensor):
        self.sites = x.indices  # the tensor the layers must be given (a submanifold layer passes it on)
        self.indices = x.indices.int().contiguous()  # spconv reads the raw int32 buffer
        self.indice_dict: dict = {}


class SubmanifoldRulebook(nn.Module):
    """A stage's shared rulebook for spconv layers (the torch backend's counterpart builds a Rulebook)."""

    def __init__(self, kernel_size: int):
        super().__init__()
        self.kernel_size = kernel_size

    def forward(self, x: SparseTensor) -> SpconvRulebook:
        return SpconvRulebook(x)


def _run(layer: nn.Module, x: SparseTensor, indices: torch.Tensor, indice_dict: dict):
    """The layer's spconv convolution with its weight -> (output features with its bias, spconv's output
    SparseConvTensor: its sites and indice_dict)."""
    spconv = import_spconv()
    features = x.features
    precision = contextlib.nullcontext()
    if features.is_cuda:
        if features.dtype == torch.bfloat16:  # spconv has no bf16 kernels; under a CUDA autocast its autograd
            features = features.half()  # functions cast their inputs to fp16 anyway
    else:
        if torch.get_num_threads() != 1:
            # Its forward and input-gradient kernels race: random sites get wrong values.
            raise VxpError(f"sparse_backend spconv: spconv's CPU kernels are wrong with several threads (torch has "
                           f"{torch.get_num_threads()}); call torch.set_num_threads(1) or use sparse_backend torch")
        # Its CPU build has no bf16 kernels: under a CPU bf16 autocast it runs in fp32, with the autocast off (its
        # GEMMs are torch.mm calls, which the autocast would make bf16).
        if features.dtype == torch.bfloat16:
            features = features.float()
        precision = torch.autocast("cpu", enabled=False)
    weight = layer.weight.permute(0, 2, 3, 4, 1).contiguous().to(features.dtype)
    tensor = spconv.SparseConvTensor(features, indices, x.spatial_shape, x.batch_size, indice_dict=indice_dict)
    with precision:
        # training=True is spconv's autograd path (on GPU its inference path has no backward), needed whenever a
        # gradient is; the bias is ours to add.
        out = layer.spconv._conv_forward(torch.is_grad_enabled(), tensor, weight, None)
    if layer.bias is None:
        return out.features, out
    return out.features + layer.bias.to(out.features.dtype), out


class SubMConv3d(sparse_conv.SubMConv3d):
    """sparse_conv.SubMConv3d run by spconv."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True):
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.spconv = _spconv_convolution(in_channels, out_channels, kernel_size, 1, 0, subm=True)

    def rulebook(self, x: SparseTensor) -> SpconvRulebook:
        return SpconvRulebook(x)

    def forward(self, x: SparseTensor, rulebook: SpconvRulebook | None = None) -> SparseTensor:
        """rulebook: the stage's SpconvRulebook for these sites (filled by the first layer), else one of its own."""
        self._check(x)
        if x.features.size(0) == 0:  # spconv takes no empty tensor: ours, with its own rulebook
            return super().forward(x, sparse_conv.submanifold_rulebook(x.indices, x.spatial_shape, self.kernel_size))
        if rulebook is None:
            rulebook = self.rulebook(x)
        elif not isinstance(rulebook, SpconvRulebook) or rulebook.sites is not x.indices:
            raise VxpError("spconv SubMConv3d: the rulebook must be an SpconvRulebook built for these sites")
        features, out = _run(self, x, rulebook.indices, rulebook.indice_dict)
        rulebook.indice_dict = out.indice_dict  # now holds this stage's pairs
        return SparseTensor(features, x.indices, x.spatial_shape, x.batch_size)


class SparseConv3d(sparse_conv.SparseConv3d):
    """sparse_conv.SparseConv3d run by spconv (output sites in spconv's order)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, padding: int = 1,
                 bias: bool = True):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, bias)
        self.spconv = _spconv_convolution(in_channels, out_channels, kernel_size, stride, padding, subm=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        shape = sparse_conv.sparse_conv_output_shape(x.spatial_shape, self.kernel_size, self.stride, self.padding)
        if x.features.size(0) == 0 or min(shape) < 1:  # spconv takes no empty tensor; ours raises on a bad grid
            return super().forward(x)
        features, out = _run(self, x, x.indices.int().contiguous(), {})
        return SparseTensor(features, out.indices.long(), shape, x.batch_size)
