"""Small building blocks shared by the networks: conv + BN + ReLU, upsampling, point MLPs,
and the model-wide BatchNorm settings and weight initialisation."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def conv_bn_relu(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """A ``kernel x kernel`` convolution (no bias: BN follows), BatchNorm, ReLU."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def upsample(in_channels: int, out_channels: int, factor: int, kernel: int = 0, bn_relu: bool = True) -> nn.Module:
    """Upsampling by an integer ``factor``: ``[B, in, H, W] -> [B, out, H * factor, W * factor]``.

    ``kernel`` 0: a transposed convolution with kernel = stride = factor, so output cells
    never overlap (a 1x1 convolution when ``factor`` is 1). An odd ``kernel`` (the released
    code's 3): a ``kernel x kernel`` transposed convolution at stride ``factor``, padded so
    that the output is exactly ``factor`` times the input (TensorFlow's "same"); at factor 1
    that is a plain ``kernel x kernel`` convolution.

    ``bn_relu``: BatchNorm and ReLU follow (no bias then). Without them the layer is linear
    with a bias, and at factor 1 with ``in == out`` channels it is the identity (the
    release's view CNNs pass their stride-1 stage on unchanged).
    """
    if not bn_relu and factor == 1 and in_channels == out_channels:
        return nn.Identity()
    bias = not bn_relu
    layer: nn.Module
    if kernel == 0:
        if factor == 1:
            layer = nn.Conv2d(in_channels, out_channels, 1, bias=bias)
        else:
            layer = nn.ConvTranspose2d(in_channels, out_channels, factor, stride=factor, bias=bias)
    elif factor == 1:
        layer = nn.Conv2d(in_channels, out_channels, kernel, padding=kernel // 2, bias=bias)
    else:
        # Output (H - 1) * s - 2 p + k + q = H * s  <=>  2 p - q = k - s, with 0 <= q < s.
        excess = kernel - factor
        padding = max(0, (excess + 1) // 2)
        output_padding = 2 * padding - excess
        layer = nn.ConvTranspose2d(
            in_channels, out_channels, kernel, stride=factor, padding=padding, output_padding=output_padding, bias=bias
        )
    if not bn_relu:
        return layer
    return nn.Sequential(layer, nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class PointMLP(nn.Sequential):
    """Shared per-point MLP: ``[N, in] -> [N, out]`` through ``layers`` x (Linear, BN, ReLU).

    This is the PointNet of the paper before the max-pool, which the scatter performs."""

    def __init__(self, in_channels: int, out_channels: int, layers: int = 1):
        modules = []
        for i in range(layers):
            modules += [
                nn.Linear(in_channels if i == 0 else out_channels, out_channels, bias=False),
                nn.BatchNorm1d(out_channels),
                nn.ReLU(inplace=True),
            ]
        super().__init__(*modules)
        self.out_channels = out_channels


def cell_linear(parts: Sequence[torch.Tensor], weights: Sequence[torch.Tensor]) -> torch.Tensor:
    """``[B, K, H, W]``: at every cell, ``sum_k weights[k] @ parts[k][b, :, h, w]``, i.e. the
    linear map ``cat(weights, 1)`` of the channel concatenation of ``parts``, without making
    that concatenation. ``parts[k]``: ``[B, C_k, H, W]``; ``weights[k]``: ``[K, C_k]``.

    Matrix products over the cells (``mm``, then ``addmm`` accumulating into the same
    output), not 1 x 1 convolutions: cuDNN convolutions use TF32 in float32 by default,
    matrix products do not, so float32 keeps the precision of a linear layer. For
    channels-last parts the cells are a view (no copy), and so is the channels-last output.

    Why not concatenate: the concatenation is written and read once more over the whole
    canvas, its backward hands each part a channel slice of the gradient (strided in
    channels-last, which the following ReLU and batch-norm backward passes take at the slow
    strided rate, or copy), and the compiled graph evaluates every part's producer at each
    element of a fused concatenation.
    """
    if not parts or len(parts) != len(weights):
        raise ValueError(f"cell_linear: {len(parts)} parts and {len(weights)} weights; expected as many, at least one")
    b, _, h, w = parts[0].shape
    out: torch.Tensor | None = None
    for part, weight in zip(parts, weights):
        cells = part.permute(0, 2, 3, 1).reshape(b * h * w, part.shape[1])
        out = cells @ weight.t() if out is None else torch.addmm(out, cells, weight.t())
    assert out is not None
    return out.reshape(b, h, w, -1).permute(0, 3, 1, 2)


def set_batch_norm(module: nn.Module, momentum: float, eps: float) -> None:
    """Sets every BatchNorm layer under ``module`` to ``momentum`` (torch's convention:
    running = (1 - momentum) * running + momentum * batch) and ``eps``."""
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.momentum, m.eps = momentum, eps


def init_he_uniform(module: nn.Module) -> None:
    """Keras's ``he_uniform`` (the released code's initialiser) for every convolution,
    transposed convolution and linear layer under ``module``: weights from
    U(+-sqrt(6 / fan_in)), biases zero. Keras counts a transposed convolution's fan-in over
    its output channels times the kernel area, as torch does for ``ConvTranspose2d``."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_uniform_(m.weight, a=0.0, mode="fan_in", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
