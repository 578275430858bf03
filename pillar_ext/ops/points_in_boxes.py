"""``points_in_boxes``: which box contains each point."""

from __future__ import annotations

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.points_in_boxes import points_in_boxes_reference
from ._checks import FLOAT_DTYPES, check_same_device, check_tensor, geometry_dtype, register_geometry_autocast


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, bev_only: bool = False) -> torch.Tensor:
    """Box membership of points.

    Args:
        points: ``[N, D]`` with D >= 3, x, y, z first (metres, the boxes' frame); other
            columns are ignored.
        boxes: ``[M, 7]`` boxes ``(x, y, z, l, w, h, heading)``, heading any real value.
        bev_only: ignore z (test the rotated rectangle only).

    Returns:
        ``[N]`` int64 on the input device: the lowest index of a box that strictly contains
        the point (|u| < l/2, |v| < w/2, |dz| < h/2 in the box frame), -1 when none does.
        Points on a face count as outside. Boxes with a non-positive size or a non-finite
        value contain nothing; NaN points are in no box. Computed in float32 (float64 when
        either input is float64), also under autocast; the compiled CPU and CUDA kernels
        give the same result.
    """
    check_tensor("points", points, dims=2, dtypes=FLOAT_DTYPES)
    if points.shape[1] < 3:
        raise ValueError(f"points must have at least 3 columns (x, y, z), got shape {tuple(points.shape)}")
    check_tensor("boxes", boxes, dims=2, dtypes=FLOAT_DTYPES, last=7)
    check_same_device(points=points, boxes=boxes)
    points, boxes = geometry_dtype(points), geometry_dtype(boxes)
    if points.dtype != boxes.dtype:
        points, boxes = points.double(), boxes.double()
    if use_compiled("points_in_boxes", points.device):
        return torch.ops.pillar_ext.points_in_boxes(points[:, :3].contiguous(), boxes, bev_only)
    return points_in_boxes_reference(points, boxes, bev_only)


if _loader.LOADED:

    @torch.library.register_fake("pillar_ext::points_in_boxes")
    def _points_in_boxes_fake(points, boxes, bev_only):
        torch._check(points.dim() == 2, lambda: "points must be [N, 3]")
        return points.new_empty((points.shape[0],), dtype=torch.int64)

    register_geometry_autocast("pillar_ext::points_in_boxes")
