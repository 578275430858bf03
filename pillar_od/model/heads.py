"""Per-pillar prediction heads (paper §3.3): classification and box regression, each
``layers`` x (3x3 conv, BN, ReLU) of ``width`` channels and a final 1x1 convolution."""

from __future__ import annotations

import math

import torch
from torch import nn

from .layers import conv_bn_relu

# Initial foreground probability of the classification output (RetinaNet's prior): starts
# the focal loss near its value for an all-background map instead of at log(2) per cell.
CLS_PRIOR = 0.01


def regression_channels(heading: str) -> int:
    """6 box offsets (dx, dy, dz, dl, dw, dh) and the heading: 1 value ("direct"), 2
    ("sincos") or 4 ("axis_sincos"); see :mod:`pillar_od.targets`."""
    return 6 + {"direct": 1, "sincos": 2, "axis_sincos": 4}[heading]


class ConvHead(nn.Sequential):
    def __init__(self, in_channels: int, width: int, layers: int, out_channels: int):
        modules = [conv_bn_relu(in_channels if i == 0 else width, width) for i in range(layers)]
        modules.append(nn.Conv2d(width if layers else in_channels, out_channels, 1))
        super().__init__(*modules)

    @property
    def output(self) -> nn.Conv2d:
        return self[-1]


class DetectionHeads(nn.Module):
    """``[B, in, H, W]`` -> class logits ``[B, K, H, W]`` and regression ``[B, R, H, W]``."""

    def __init__(self, in_channels: int, num_classes: int, width: int, layers: int, heading: str):
        super().__init__()
        self.cls = ConvHead(in_channels, width, layers, num_classes)
        self.reg = ConvHead(in_channels, width, layers, regression_channels(heading))
        nn.init.normal_(self.cls.output.weight, std=0.01)
        nn.init.constant_(self.cls.output.bias, -math.log((1 - CLS_PRIOR) / CLS_PRIOR))
        nn.init.normal_(self.reg.output.weight, std=0.01)
        nn.init.zeros_(self.reg.output.bias)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.cls(features), self.reg(features)
