"""``points_in_boxes``: which box contains each point."""

from __future__ import annotations

import torch

from .._loader import use_compiled
from ..reference.points_in_boxes import points_in_boxes_reference
from ._checks import FLOAT_DTYPES, check_same_device, check_tensor, geometry_dtype


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, bev_only: bool = False) -> torch.Tensor:
    """Box membership of points.

    Args:
        points: ``[N, D]`` with D >= 3, x, y, z first (metres, the boxes' frame).
        boxes: ``[M, 7]`` boxes ``(x, y, z, l, w, h, heading)``.
        bev_only: ignore z (test the rotated rectangle only).

    Returns:
        ``[N]`` int64: the lowest index of a box that strictly contains the point (|u| < l/2,
        |v| < w/2, |dz| < h/2 in the box frame), -1 when none does.
    """
    check_tensor("points", points, dims=2, dtypes=FLOAT_DTYPES)
    if points.shape[1] < 3:
        raise ValueError(f"points must have at least 3 columns (x, y, z), got shape {tuple(points.shape)}")
    check_tensor("boxes", boxes, dims=2, dtypes=FLOAT_DTYPES, last=7)
    check_same_device(points=points, boxes=boxes)
    points, boxes = geometry_dtype(points), geometry_dtype(boxes)
    if use_compiled("points_in_boxes", points.device):
        return torch.ops.pillar_ext.points_in_boxes(points[:, :3].contiguous(), boxes.to(points.dtype), bev_only)
    return points_in_boxes_reference(points, boxes, bev_only)
