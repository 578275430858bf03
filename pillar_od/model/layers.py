"""Small building blocks shared by the networks: conv + BN + ReLU, and point MLPs."""

from __future__ import annotations

from torch import nn


def conv_bn_relu(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """A ``kernel x kernel`` convolution (no bias: BN follows), BatchNorm, ReLU."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def upsample_bn_relu(in_channels: int, out_channels: int, factor: int) -> nn.Sequential:
    """Upsampling by an integer ``factor`` with a transposed convolution (kernel = stride =
    factor, so output cells never overlap); a 1x1 convolution when ``factor`` is 1."""
    if factor == 1:
        layer = nn.Conv2d(in_channels, out_channels, 1, bias=False)
    else:
        layer = nn.ConvTranspose2d(in_channels, out_channels, factor, stride=factor, bias=False)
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
