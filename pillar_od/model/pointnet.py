"""Point-side networks: the PointNet on decorated points, the per-view embeddings, the
parallel point-wise branch and the fusion MLP, and the point <-> pillar moves between them.

Point -> pillar is :func:`pillar_ext.scatter_max` into a flat ``[B * H * W, C]`` buffer; read
as ``[B, H, W, C]`` and permuted to ``[B, C, H, W]`` it is already a channels-last canvas, so
no copy is made. Pillar -> point is :func:`pillar_ext.bilinear_gather` at each point's
continuous cell coordinates (bilinear, or nearest for the ablation).
"""

from __future__ import annotations

import torch

import pillar_ext

from .layers import PointMLP
from .views import Grid

__all__ = ["PointMLP", "gather_from_canvas", "scatter_to_canvas"]


def scatter_to_canvas(
    features: torch.Tensor, pillar: torch.Tensor, batch_size: int, grid: Grid, channels_last: bool = True
) -> torch.Tensor:
    """Max-pools point ``features [N, C]`` into their pillars.

    Args:
        pillar: ``[N]`` int64 flat pillar index (``b * H * W + r * W + c``), -1 to skip.

    Returns:
        ``[B, C, H, W]`` canvas, 0 in empty pillars; channels-last in memory unless
        ``channels_last`` is False (then contiguous).
    """
    h, w = grid.shape
    pooled, _ = pillar_ext.scatter_max(features, pillar, batch_size * h * w, check_index=False)
    canvas = pooled.view(batch_size, h, w, features.shape[1]).permute(0, 3, 1, 2)
    return canvas if channels_last else canvas.contiguous()


def gather_from_canvas(
    canvas: torch.Tensor, coords: torch.Tensor, point_batch: torch.Tensor, valid: torch.Tensor, mode: str
) -> torch.Tensor:
    """``[N, C]`` features of ``canvas [B, C, H, W]`` at points' cell coordinates
    ``coords [N, 2]`` (column first, in the canvas's cells); 0 for points not ``valid``."""
    sampled = pillar_ext.bilinear_gather(canvas, coords, point_batch, mode=mode)
    return sampled * valid[:, None].to(sampled.dtype)
