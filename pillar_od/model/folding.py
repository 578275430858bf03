"""Inference only: every evaluation-mode BatchNorm2d folded into the convolution before it,
and on CUDA the convolution, its bias, a residual and the ReLU as one cuDNN call.

    model = fold_batch_norms(copy.deepcopy(model).eval())   # same outputs to float rounding

Why: in the compiled bf16 frame every convolution of the view CNNs, the backbone and the
heads is followed by a pointwise kernel (BatchNorm, the residual sum, ReLU) that reads the
convolution's output and writes it again, a full-canvas round trip per layer; these took
about 1.1 ms of the frame's 5.1 ms of device time on an H100 (2026-12-24,
docs/benchmarks.md). cuDNN can apply bias, residual and ReLU in the convolution's own
epilogue (``torch.cudnn_convolution_add_relu``), while the values are still in registers,
once the BatchNorm is a bias. Inductor cannot: a cuDNN convolution is an external kernel to it.

In evaluation mode a BatchNorm is the per-channel affine map ``y = (x - mean) * s + beta``
with ``s = gamma / sqrt(var + eps)``, so ``BN(conv(x, W) + c) = conv(x, W * s) + (c - mean)
* s + beta``: the folded weight scales each output channel's filter by ``s``. The fold is
computed in float64 and stored in the weight's dtype.

What is folded (the structures :mod:`pillar_od.model.layers`, :mod:`.view_net` and the
heads build): ``conv_bn_relu`` (Conv2d, BN, ReLU), the view CNNs' :class:`BasicBlock` (both
convolutions and the projection shortcut), and ``upsample``'s (transposed convolution or
:class:`PatchUpsample` or 1x1 convolution, BN, ReLU). Anything else stays as it is (the
point MLPs' BatchNorm1d among them: Inductor already fuses their affine map into the ReLU).

The fused call is an operator, ``pillar_od::conv2d_bias_relu``, with a fake kernel, so a
compiled frame keeps it as one node (``torch.compile(fullgraph=True)``). On the CPU, and on
CUDA where cuDNN is off, it is ``relu(conv2d(x, W, b) + residual)``.
"""

from __future__ import annotations

from typing import TypeVar

import torch
import torch.nn.functional as F
from torch import nn

from .layers import PatchUpsample, patch_upsample, uses_patch_product
from .view_net import BasicBlock

M = TypeVar("M", bound=nn.Module)


def fold_batch_norms(model: M) -> M:
    """``model`` with its conv + BatchNorm (+ ReLU) structures replaced by their folded forms
    (module docstring), in place; returns ``model``. Raises ValueError when ``model`` is in
    training mode: a training BatchNorm normalises by the batch's statistics, which no
    fixed weight can reproduce."""
    if model.training:
        raise ValueError(
            "fold_batch_norms: the model is in training mode; call .eval() first (folding is inference only)"
        )
    _fold_children(model)
    return model


def _fold_children(module: nn.Module) -> None:
    for name, child in module.named_children():
        folded = _folded(child)
        if folded is not None:
            setattr(module, name, folded)
        else:
            _fold_children(child)


def _folded(module: nn.Module) -> nn.Module | None:
    """The folded replacement of ``module``, or None when it is not a foldable structure."""
    if isinstance(module, BasicBlock):
        return FoldedBasicBlock(module)
    if not isinstance(module, nn.Sequential) or len(module) not in (2, 3):
        return None
    layers = list(module)
    if not isinstance(layers[1], nn.BatchNorm2d) or layers[1].training:
        return None
    relu = len(layers) == 3
    if relu and not isinstance(layers[2], nn.ReLU):
        return None
    if type(layers[0]) is nn.Conv2d:
        return FoldedConv2d(layers[0], layers[1], relu)
    if isinstance(layers[0], nn.ConvTranspose2d):  # PatchUpsample is one too
        return FoldedUpsample(layers[0], layers[1], relu)
    return None


@torch.no_grad()
def folded_parameters(
    weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.BatchNorm2d, out_dim: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(weight * s, (bias - mean) * s + beta)`` with ``s = gamma / sqrt(var + eps)`` along
    ``weight``'s output-channel dimension ``out_dim`` (0 for Conv2d, 1 for ConvTranspose2d),
    computed in float64 and returned in ``weight``'s dtype, without gradients. ``bias`` None
    counts as zeros."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("fold_batch_norms: a BatchNorm2d without running statistics cannot be folded")
    mean, var = bn.running_mean.double(), bn.running_var.double()
    gamma = bn.weight.double() if bn.weight is not None else torch.ones_like(mean)
    beta = bn.bias.double() if bn.bias is not None else torch.zeros_like(mean)
    scale = gamma / torch.sqrt(var + bn.eps)
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    folded_weight = (weight.double() * scale.view(shape)).to(weight.dtype)
    shift = bias.double() - mean if bias is not None else -mean
    folded_bias = (shift * scale + beta).to(weight.dtype)
    return folded_weight, folded_bias


class FoldedConv2d(nn.Module):
    """``Conv2d`` + eval ``BatchNorm2d`` (+ ``ReLU``) as one convolution with a bias; with
    ``relu``, and a ``residual`` passed to :meth:`forward`, ``relu(conv(x) + residual)``.
    Weight and bias are buffers: inference holds no trainable parameters."""

    weight: torch.Tensor
    bias: torch.Tensor

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d, relu: bool):
        super().__init__()
        if conv.groups != 1 or conv.dilation != (1, 1) or not isinstance(conv.padding, tuple):
            raise ValueError(
                f"fold_batch_norms: only ungrouped, undilated, explicitly padded convolutions fold ({conv})"
            )
        weight, bias = folded_parameters(conv.weight, conv.bias, bn, out_dim=0)
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)
        self.stride, self.padding = list(conv.stride), list(conv.padding)
        self.relu = relu

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        weight, bias, x, residual = _autocast_operands(self.weight, self.bias, x, residual)
        if not self.relu:
            if residual is not None:
                raise ValueError("FoldedConv2d: a residual needs the ReLU (the fused form is relu(conv + residual))")
            return F.conv2d(x, weight, bias, self.stride, self.padding)
        return conv2d_bias_relu(x, weight, bias, residual, self.stride, self.padding)


class FoldedUpsample(nn.Module):
    """``upsample``'s transposed convolution (or :class:`PatchUpsample`) + eval BatchNorm2d
    (+ ReLU), the BatchNorm folded into its weight and bias. The ReLU stays a separate
    operation (cuDNN has no fused transposed convolution), which a compiled graph fuses into
    the patch product's depth-to-space copy."""

    weight: torch.Tensor
    bias: torch.Tensor

    def __init__(self, up: nn.ConvTranspose2d, bn: nn.BatchNorm2d, relu: bool):
        super().__init__()
        if up.groups != 1 or up.dilation != (1, 1) or not isinstance(up.padding, tuple):
            raise ValueError(f"fold_batch_norms: only ungrouped, undilated transposed convolutions fold ({up})")
        weight, bias = folded_parameters(up.weight, up.bias, bn, out_dim=1)
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)
        self.patch = isinstance(up, PatchUpsample)
        self.stride, self.padding = list(up.stride), list(up.padding)
        self.output_padding = list(up.output_padding)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.patch and uses_patch_product(x):
            y = patch_upsample(x, self.weight, self.bias)
        else:
            y = F.conv_transpose2d(x, self.weight, self.bias, self.stride, self.padding, self.output_padding)
        return torch.relu(y) if self.relu else y


class FoldedBasicBlock(nn.Module):
    """:class:`BasicBlock` folded: ``relu(conv2'(relu(conv1'(x))) + shortcut'(x))``, each
    primed convolution carrying its BatchNorm as a bias, the second with the residual sum
    and the ReLU in its epilogue."""

    def __init__(self, block: BasicBlock):
        super().__init__()
        self.conv1 = FoldedConv2d(block.conv1, block.bn1, relu=True)
        self.conv2 = FoldedConv2d(block.conv2, block.bn2, relu=True)
        self.shortcut: nn.Module = nn.Identity()
        if not isinstance(block.shortcut, nn.Identity):
            conv, bn = list(block.shortcut.children())  # BasicBlock's projection: Sequential(Conv2d, BN)
            assert isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)
            self.shortcut = FoldedConv2d(conv, bn, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(x), residual=self.shortcut(x))


def _autocast_operands(
    weight: torch.Tensor, bias: torch.Tensor, x: torch.Tensor, residual: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The operands in the dtype the convolution computes in: autocast's for ``x``'s device
    when it is on (autocast does not look into the fused operator), else ``x``'s."""
    device = x.device.type
    dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else x.dtype
    cast = [t if t is None or t.dtype == dtype else t.to(dtype) for t in (weight, bias, x, residual)]
    return cast[0], cast[1], cast[2], cast[3]  # type: ignore[return-value]  # only residual may be None


def conv2d_bias_relu(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    residual: torch.Tensor | None,
    stride: list[int],
    padding: list[int],
) -> torch.Tensor:
    """``relu(conv2d(x, weight, bias, stride, padding) + residual)`` (no residual: without
    the sum), one cuDNN call on CUDA. ``x [B, C, H, W]``, ``weight [K, C, kh, kw]``,
    ``bias [K]``, ``residual`` the output's shape; all of one dtype. Inference only (no
    autograd): a tensor that requires a gradient is refused."""
    if any(t is not None and t.requires_grad for t in (x, weight, bias, residual)):
        raise ValueError("conv2d_bias_relu is inference only: its operands must not require gradients")
    if not x.dtype == weight.dtype == bias.dtype or (residual is not None and residual.dtype != x.dtype):
        raise ValueError(
            f"conv2d_bias_relu: operands of one dtype expected, got x {x.dtype}, weight {weight.dtype}, "
            f"bias {bias.dtype}" + ("" if residual is None else f", residual {residual.dtype}")
        )
    return _conv2d_bias_relu(x, weight, bias, residual, stride, padding)


def _uses_cudnn(x: torch.Tensor) -> bool:
    return x.is_cuda and torch.backends.cudnn.is_available() and torch.backends.cudnn.enabled


@torch.library.custom_op("pillar_od::conv2d_bias_relu", mutates_args=())
def _conv2d_bias_relu(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    residual: torch.Tensor | None,
    stride: list[int],
    padding: list[int],
) -> torch.Tensor:
    """:func:`conv2d_bias_relu` as one operator (see there)."""
    if not _uses_cudnn(x):
        y = F.conv2d(x, weight, bias, stride, padding)
        if residual is not None:
            y = y + residual
        return torch.relu(y)
    if residual is not None:
        return torch.cudnn_convolution_add_relu(x, weight, residual, 1.0, bias, stride, padding, [1, 1], 1)
    if _output_shape(x, weight, stride, padding) == x.shape:
        # cuDNN's graph always reads a residual; torch's cudnn_convolution_relu hands it the
        # uninitialised output with a zero scale, and 0 * NaN is NaN wherever that memory
        # held one. The input itself, of the same shape, is finite wherever the output is.
        return torch.cudnn_convolution_add_relu(x, weight, x, 0.0, bias, stride, padding, [1, 1], 1)
    # A change of shape (stride or channels): no finite tensor of the output's shape is at
    # hand, so the sum and ReLU stay a separate pass.
    return torch.relu(F.conv2d(x, weight, bias, stride, padding))


@_conv2d_bias_relu.register_fake
def _(x, weight, bias, residual, stride, padding):
    out = F.conv2d(x, weight, bias, stride, padding)
    return torch.empty_like(out)


def _output_shape(x: torch.Tensor, weight: torch.Tensor, stride: list[int], padding: list[int]) -> torch.Size:
    b, _, h, w = x.shape
    kh, kw = weight.shape[2], weight.shape[3]
    return torch.Size(
        (b, weight.shape[0], (h + 2 * padding[0] - kh) // stride[0] + 1, (w + 2 * padding[1] - kw) // stride[1] + 1)
    )
