"""The per-view CNN of the multi-view feature learning (paper §4, Table 7).

ResNet stages at strides 1, 2, 2 (1/1, 1/2, 1/4 of the view grid), each stage's output
upsampled back to full resolution and concatenated, so the pillar -> point gather reads
multi-scale features at one set of coordinates; optionally a 3x3 convolution fuses the
concatenation (the released code's 384 -> 128). The choices where the release differs
from ours are :class:`ViewNetConfig` keys (docs/fidelity.md).
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from ..config import ViewNetConfig
from .layers import (
    LayerBNReLU,
    batch_norm_add_relu_2d,
    batch_norm_relu_2d,
    cell_linear,
    fuses_branch_norms,
    normalised_cell_linear,
    upsample,
)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv + BN, identity (or 1x1 projection) shortcut, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )
        # The first BN + ReLU as one op in CUDA training (see batch_norm_relu_2d).
        self.fused_batch_norm: bool | None = None
        # The second BN, the shortcut sum and the ReLU as one op too, where the first fuses
        # (batch_norm_add_relu_2d); else Inductor fuses them. Off unless set
        # (train.fused_residual_norm): not yet measured on a GPU.
        self.fused_residual_norm = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(batch_norm_relu_2d(self.bn1, self.conv1(x), self.fused_batch_norm))
        if self.fused_residual_norm:
            return batch_norm_add_relu_2d(self.bn2, y, self.shortcut(x), self.fused_batch_norm)
        return self.relu(self.bn2(y) + self.shortcut(x))


class ViewNet(nn.Module):
    """``[B, in, H, W] -> [B, config.out_channels, H, W]``; H / sections and W must be
    divisible by the product of the strides (checked by the config).

    ``sections``: the canvas holds that many independent sub-canvases stacked along its rows
    (the XZ view's two sides); each runs through the network on its own, with shared
    weights, so no convolution reads across the seam.
    """

    def __init__(self, in_channels: int, config: ViewNetConfig, sections: int = 1):
        super().__init__()
        self.sections = sections
        self.second_stage_from_input = config.second_stage_from_input
        self.stages = nn.ModuleList()
        self.upsamples = nn.ModuleList()
        channels, total_stride = in_channels, 1
        for i, stride in enumerate(config.strides):
            if i == 1 and config.second_stage_from_input:
                # The release's res2 reads the canvas, beside res1, and res3 reads res2.
                channels, total_stride = in_channels, 1
            blocks = [BasicBlock(channels, config.channels, stride)]
            blocks += [BasicBlock(config.channels, config.channels) for _ in range(config.blocks - 1)]
            self.stages.append(nn.Sequential(*blocks))
            channels = config.channels
            total_stride *= stride
            self.upsamples.append(
                upsample(
                    config.channels,
                    config.upsample_channels,
                    total_stride,
                    kernel=config.upsample_kernel,
                    bn_relu=config.upsample_bn_relu,
                )
            )
        concatenated = len(config.strides) * config.upsample_channels
        self.branch_channels = config.upsample_channels
        # The release's fusing convolution is linear (bias, no BN or ReLU): the gathered
        # features then go through the fusion MLP's BN and ReLU.
        self.fuse = (
            nn.Conv2d(concatenated, config.fuse_channels, 3, padding=1) if config.fuse_channels else nn.Identity()
        )
        self.out_channels = config.out_channels
        # The upsampled branches' batch norms + ReLU as one op writing their concatenation,
        # which the fusion's first layer then multiplies in one product
        # (layers.normalised_cell_linear), where the fused batch norm applies. Off unless
        # set (train.branch_norm_cat): not yet measured on a GPU.
        self.branch_norm_cat = False

    def forward(self, canvas: torch.Tensor, cell_weight: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, out_channels, H, W]`` the view's features of ``canvas [B, in, H, W]``; with
        ``cell_weight [K, out_channels]``, ``[B, K, H, W]``: those features through that
        linear map at every cell (the fusion's first layer applied before the gather,
        :meth:`pillar_od.model.detector.PillarOD._fuses_before_gather`).

        Without a fusing convolution the features are the stages' concatenated outputs, and
        the map is then applied to each stage's output with its columns of the weight and
        summed (:func:`cell_linear`), so the 3 x 128-channel concatenation is never made."""
        s = self.sections
        if s > 1:
            b, c, h, w = canvas.shape
            # [B, C, S * h, W] -> [B * S, C, h, W]: rows of section k are k * h .. (k + 1) * h.
            canvas = canvas.reshape(b, c, s, h // s, w).transpose(1, 2).reshape(b * s, c, h // s, w)
        stage_outputs = []
        x = canvas
        for i, stage in enumerate(self.stages):
            x = stage(canvas if i == 1 and self.second_stage_from_input else x)
            stage_outputs.append(x)
        if cell_weight is not None and isinstance(self.fuse, nn.Identity) and self._may_normalise_branches_together():
            out = self._branches_through(stage_outputs, cell_weight)
        else:
            outputs = [up(x) for up, x in zip(self.upsamples, stage_outputs)]
            if cell_weight is None:
                out = self.fuse(torch.cat(outputs, dim=1))
            elif isinstance(self.fuse, nn.Identity):
                out = cell_linear(outputs, cell_weight.split(self.branch_channels, dim=1))
            else:
                out = cell_linear([self.fuse(torch.cat(outputs, dim=1))], [cell_weight])
        if s > 1:
            bs, c, h, w = out.shape
            out = out.reshape(bs // s, s, c, h, w).transpose(1, 2).reshape(bs // s, c, s * h, w)
        return out

    def _may_normalise_branches_together(self) -> bool:
        """:attr:`branch_norm_cat` is on and every branch is a layer + batch norm + ReLU."""
        return self.branch_norm_cat and all(isinstance(up, LayerBNReLU) for up in self.upsamples)

    def _branches_through(self, stage_outputs: list[torch.Tensor], cell_weight: torch.Tensor) -> torch.Tensor:
        """The upsampled branches of ``stage_outputs`` through ``cell_weight`` (the view's
        columns of the fusion's first layer): as one normalised product where the branches'
        batch norms fuse (:func:`~pillar_od.model.layers.normalised_cell_linear`), else
        branch by branch as :func:`~pillar_od.model.layers.cell_linear`."""
        ups = [cast(LayerBNReLU, up) for up in self.upsamples]
        parts = [up[0](x) for up, x in zip(ups, stage_outputs)]
        norms = [cast(nn.BatchNorm2d, up[1]) for up in ups]
        if fuses_branch_norms(norms, parts, [up.fused_batch_norm for up in ups]):
            return normalised_cell_linear(norms, parts, cell_weight)
        outputs = [batch_norm_relu_2d(norm, part, up.fused_batch_norm) for norm, part, up in zip(norms, parts, ups)]
        return cell_linear(outputs, cell_weight.split(self.branch_channels, dim=1))


def set_branch_norm_cat(module: nn.Module, on: bool) -> None:
    """Sets :attr:`ViewNet.branch_norm_cat` on every view CNN under ``module``."""
    for m in module.modules():
        if isinstance(m, ViewNet):
            m.branch_norm_cat = on


def set_fused_residual_norm(module: nn.Module, on: bool) -> None:
    """Sets :attr:`BasicBlock.fused_residual_norm` on every basic block under ``module``."""
    for m in module.modules():
        if isinstance(m, BasicBlock):
            m.fused_residual_norm = on
