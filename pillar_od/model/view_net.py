"""The per-view CNN of the multi-view feature learning (paper §4, Table 7).

ResNet stages at strides 1, 2, 2 (1/1, 1/2, 1/4 of the view grid), each stage's output
upsampled back to full resolution and concatenated, so the pillar -> point gather reads
multi-scale features at one set of coordinates.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import ViewNetConfig
from .layers import upsample_bn_relu


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv + BN, identity (or 1x1 projection) shortcut, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + self.shortcut(x))


class ViewNet(nn.Module):
    """``[B, in, H, W] -> [B, len(strides) * upsample_channels, H, W]``; H and W must be
    divisible by the product of the strides (checked by the config)."""

    def __init__(self, in_channels: int, config: ViewNetConfig):
        super().__init__()
        self.stages = nn.ModuleList()
        self.upsamples = nn.ModuleList()
        channels, total_stride = in_channels, 1
        for stride in config.strides:
            blocks = [BasicBlock(channels, config.channels, stride)]
            blocks += [BasicBlock(config.channels, config.channels) for _ in range(config.blocks - 1)]
            self.stages.append(nn.Sequential(*blocks))
            channels = config.channels
            total_stride *= stride
            self.upsamples.append(upsample_bn_relu(config.channels, config.upsample_channels, total_stride))
        self.out_channels = len(config.strides) * config.upsample_channels

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        outputs = []
        x = canvas
        for stage, upsample in zip(self.stages, self.upsamples):
            x = stage(x)
            outputs.append(upsample(x))
        return torch.cat(outputs, dim=1)
