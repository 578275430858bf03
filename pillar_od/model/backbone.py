"""The PointPillars BEV backbone (paper §4 and Table 7).

Three blocks of 4 / 6 / 6 3x3 convolutions (128 / 128 / 256 channels); block i starts with
a convolution at ``strides[i]``; each block's output is upsampled by ``upsample_strides[i]``
to the common output stride and the results are concatenated. Vehicle: strides (2, 1, 2),
upsampling (1, 1, 2), output 1/2 of the BEV grid; pedestrian: (1, 2, 2) and (1, 2, 4),
output at full resolution.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import BackboneConfig
from .layers import conv_bn_relu, upsample_bn_relu


class PillarBackbone(nn.Module):
    """``[B, in, H, W] -> [B, sum(upsample_channels), H / s, W / s]`` with ``s`` the output
    stride (:attr:`BackboneConfig.output_stride`)."""

    def __init__(self, in_channels: int, config: BackboneConfig):
        super().__init__()
        self.blocks = nn.ModuleList()
        self.upsamples = nn.ModuleList()
        channels = in_channels
        for layers, width, stride, up, up_width in zip(
            config.layers, config.channels, config.strides, config.upsample_strides, config.upsample_channels
        ):
            convs = [conv_bn_relu(channels, width, stride=stride)]
            convs += [conv_bn_relu(width, width) for _ in range(layers - 1)]
            self.blocks.append(nn.Sequential(*convs))
            self.upsamples.append(upsample_bn_relu(width, up_width, up))
            channels = width
        self.out_channels = sum(config.upsample_channels)
        self.output_stride = config.output_stride

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        outputs = []
        x = canvas
        for block, upsample in zip(self.blocks, self.upsamples):
            x = block(x)
            outputs.append(upsample(x))
        return torch.cat(outputs, dim=1)
