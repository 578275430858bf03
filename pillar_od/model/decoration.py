"""Point decoration: the per-point input features of the PointNet.

Each point keeps its raw values (x, y, z and the sensor features) and gains, for every view,
statistics of the pillar it falls in: its offset to the pillar's centre, its offset to the
mean of the pillar's points, the pillar's point count and the pillar's covariance. The
released code used 46 such features; ours are chosen by :class:`DecorationConfig`.

Pillar sums use ``index_add_`` into a dense ``[B * H * W]`` buffer (no ``unique``, so no
host synchronisation and no data-dependent shapes). Everything runs in float32: the
covariance is computed about the pillar mean in a second pass, which avoids the
cancellation of E[p p^T] - mu mu^T at 75 m from the origin.
"""

from __future__ import annotations

import torch

from ..config import DecorationConfig
from .views import Projection, View


def decoration_width(num_point_features: int, num_views: int, config: DecorationConfig) -> int:
    """Number of decorated features per point."""
    per_view = 2 * config.center_offsets + 3 * config.mean_offsets + config.point_count + 6 * config.covariance
    return 3 + num_point_features + num_views * per_view


_COVARIANCE_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def pillar_statistics(xyz: torch.Tensor, pillar: torch.Tensor, num_pillars: int, config: DecorationConfig):
    """Per-point features of each point's pillar.

    Args:
        xyz: ``[N, 3]`` float32 point positions, metres.
        pillar: ``[N]`` int64 flat pillar index in ``[0, num_pillars)``, -1 for points outside.
        num_pillars: size of the flat canvas (``B * H * W``).

    Returns:
        ``[N, k]`` float32: mean offsets (3), log(1 + count) (1), covariance (6), as enabled;
        zeros for points outside the grid.
    """
    n = xyz.shape[0]
    valid = pillar >= 0
    index = pillar.clamp(min=0)
    weight = valid.to(xyz.dtype)
    count = xyz.new_zeros(num_pillars).index_add_(0, index, weight)
    point_count = count[index].clamp(min=1.0)
    out = []
    if config.mean_offsets or config.covariance:
        total = xyz.new_zeros(num_pillars, 3).index_add_(0, index, xyz * weight[:, None])
        mean = total[index] / point_count[:, None]
        offset = (xyz - mean) * weight[:, None]
        if config.mean_offsets:
            out.append(offset)
    if config.point_count:
        out.append(torch.log1p(point_count) * weight)
    if config.covariance:
        products = torch.stack([offset[:, i] * offset[:, j] for i, j in _COVARIANCE_PAIRS], dim=1)
        cov = xyz.new_zeros(num_pillars, 6).index_add_(0, index, products)
        out.append(cov[index] / point_count[:, None] * weight[:, None])
    if not out:
        return xyz.new_zeros(n, 0)
    return torch.cat([o if o.dim() == 2 else o[:, None] for o in out], dim=1)


def decorate(
    points: torch.Tensor,
    point_batch: torch.Tensor,
    batch_size: int,
    views: list[View],
    projections: list[Projection],
    config: DecorationConfig,
) -> torch.Tensor:
    """``[N, decoration_width(...)]`` float32 features of ``points [N, 3 + F]``.

    ``projections[i]`` is ``views[i].project(points[:, :3])``; ``point_batch [N]`` gives each
    point's frame in a batch of ``batch_size``.
    """
    points = points.float()
    xyz = points[:, :3]
    features = [points]
    for view, projection in zip(views, projections):
        valid = projection.valid
        if config.center_offsets:
            features.append(view.center_offsets(xyz, projection.coords) * valid[:, None])
        if config.mean_offsets or config.point_count or config.covariance:
            pillar = projection.pillar_index(point_batch, view.grid)
            features.append(pillar_statistics(xyz, pillar, batch_size * view.grid.num_cells, config))
    return torch.cat(features, dim=1)
