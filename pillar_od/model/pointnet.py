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

__all__ = ["OFF_GRID", "CanvasMax", "PointMLP", "gather_from_canvas", "scatter_to_canvas"]

# Devices on which a scatter that needs no gradient keeps no argmax
# (pillar_ext.scatter_max_values: the same canvas without the 8-byte argmax at every cell
# and channel). CUDA since its segment-sorted kernel: the compiled bf16 frame took 5.61 ms
# against 6.03 with scatter_max's atomic keys (H200, one call, 2026-12-24,
# docs/benchmarks.md). tools/bench_model.py --scatter-values-only overrides it.
VALUES_ONLY_DEVICES: set[str] = {"cpu", "cuda"}

# Devices on which a scatter that needs a gradient (training) is scatter_max_values too: its
# backward keeps winners [N, C] bool (a byte per point and channel) where scatter_max keeps
# and fills an int64 argmax [S, C] over every canvas cell. CUDA: at batch 8 on 512 x 512
# (N = 1.2M, S = 2.1M, C = 128) that argmax is 2.1 GB a call, whose fills took 2.0 ms of the
# H100 training step and its backward's reads 1.4 ms (winners: 150 MB; not yet timed on a
# GPU). CPU: 100k points x 128 on a 512 x 512 canvas, forward + backward, 2 cores
# (2026-12-25): float32 169-179 ms against 310-347 with scatter_max, bfloat16 104-140
# against 260-321.
TRAINING_VALUES_ONLY_DEVICES: set[str] = {"cpu", "cuda"}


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
    segments = batch_size * h * w
    wants_grad = features.requires_grad and torch.is_grad_enabled()
    if features.device.type in (TRAINING_VALUES_ONLY_DEVICES if wants_grad else VALUES_ONLY_DEVICES):
        pooled = pillar_ext.scatter_max_values(features, pillar, segments, check_index=False)
    else:
        pooled, _ = pillar_ext.scatter_max(features, pillar, segments, check_index=False)
    canvas = pooled.view(batch_size, h, w, features.shape[1]).permute(0, 3, 1, 2)
    return canvas if channels_last else canvas.contiguous()


class CanvasMax:
    """:func:`scatter_to_canvas` over points that come in chunks: ``add`` each chunk's
    ``features [n, C]`` and ``pillar [n]``, then ``canvas()`` is the canvas one call over all
    of them gives (a maximum does not depend on the order; 0 in pillars no chunk reached).
    Holds one ``[B * H * W, C]`` buffer and a mask of the reached pillars; no gradients."""

    def __init__(self, batch_size: int, grid: Grid, channels_last: bool = True):
        self.batch_size, self.grid, self.channels_last = batch_size, grid, channels_last
        self._peak: torch.Tensor | None = None
        self._reached: torch.Tensor | None = None

    @torch.no_grad()
    def add(self, features: torch.Tensor, pillar: torch.Tensor) -> None:
        h, w = self.grid.shape
        pooled, argmax = pillar_ext.scatter_max(features, pillar, self.batch_size * h * w, check_index=False)
        reached = argmax[:, 0] >= 0 if argmax.shape[1] else argmax.new_zeros(argmax.shape[0], dtype=torch.bool)
        # Empty pillars of this chunk must not win over a reached pillar's (possibly
        # negative) maximum from another chunk.
        pooled.masked_fill_(~reached[:, None], float("-inf"))
        if self._peak is None or self._reached is None:
            self._peak, self._reached = pooled, reached
        else:
            torch.maximum(self._peak, pooled, out=self._peak)
            self._reached |= reached

    def canvas(self) -> torch.Tensor:
        """``[B, C, H, W]``, as :func:`scatter_to_canvas` returns it."""
        if self._peak is None or self._reached is None:
            raise RuntimeError("CanvasMax.canvas() before any add()")
        h, w = self.grid.shape
        pooled = self._peak.masked_fill_(~self._reached[:, None], 0.0)
        canvas = pooled.view(self.batch_size, h, w, pooled.shape[1]).permute(0, 3, 1, 2)
        return canvas if self.channels_last else canvas.contiguous()


# Cell coordinates (column, row) that no bilinear or nearest tap of any grid reaches: where
# gather_from_canvas sends the points that are not valid.
OFF_GRID = -4.0


def gather_from_canvas(
    canvas: torch.Tensor, coords: torch.Tensor, point_batch: torch.Tensor, valid: torch.Tensor, mode: str
) -> torch.Tensor:
    """``[N, C]`` features of ``canvas [B, C, H, W]`` at points' cell coordinates
    ``coords [N, 2]`` (column first, in the canvas's cells); 0 for points not ``valid``
    (whatever their coordinates, NaN included), which get no gradient either."""
    # The points that are not valid sample at OFF_GRID, where every neighbour is out of
    # bounds: the gather writes their zeros itself and its backward skips them. Multiplying
    # the [N, C] output by the mask instead cost a full read and write of it, forward and
    # backward: 1.6 ms of a batch-8 training step on an H100 (2026-12-25, docs/benchmarks.md).
    coords = torch.where(valid[:, None], coords, OFF_GRID)
    # point_batch is valid by construction (collate; PillarOD.forward checks it on the CPU).
    return pillar_ext.bilinear_gather(canvas, coords, point_batch, mode=mode, check_index=False)
