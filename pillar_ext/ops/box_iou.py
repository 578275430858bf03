"""``box_iou_bev`` and ``box_iou_3d``: rotated-box overlap."""

from __future__ import annotations

import torch

from .._loader import use_compiled
from ..reference.box_iou import box_iou_reference
from ._checks import FLOAT_DTYPES, check_same_device, check_tensor, geometry_dtype


def _box_iou(a: torch.Tensor, b: torch.Tensor, iou_type: str, aligned: bool) -> torch.Tensor:
    check_tensor("a", a, dims=2, dtypes=FLOAT_DTYPES, last=7)
    check_tensor("b", b, dims=2, dtypes=FLOAT_DTYPES, last=7)
    check_same_device(a=a, b=b)
    if aligned and a.shape[0] != b.shape[0]:
        raise ValueError(f"aligned=True needs as many rows in b as in a ({a.shape[0]}), got {b.shape[0]}")
    a, b = geometry_dtype(a), geometry_dtype(b)
    if a.dtype != b.dtype:
        a, b = a.double(), b.double()
    if use_compiled("box_iou", a.device):
        return torch.ops.pillar_ext.box_iou(a, b, iou_type, aligned)
    return box_iou_reference(a, b, iou_type, aligned)


def box_iou_bev(a: torch.Tensor, b: torch.Tensor, aligned: bool = False) -> torch.Tensor:
    """Rotated bird's-eye-view IoU.

    Args:
        a: ``[N, 7]`` boxes ``(x, y, z, l, w, h, heading)``: geometric centre in metres, l along
            the heading, heading in radians counter-clockwise about +z from +x (any value).
        b: ``[M, 7]`` boxes (``[N, 7]`` when ``aligned``).
        aligned: pair row i of ``a`` with row i of ``b``.

    Returns:
        ``[N, M]`` (``[N]`` when aligned) in [0, 1], float32 (float64 for float64 input). Boxes
        with a non-positive size or a non-finite value overlap nothing (IoU 0).
    """
    return _box_iou(a, b, "bev", aligned)


def box_iou_3d(a: torch.Tensor, b: torch.Tensor, aligned: bool = False) -> torch.Tensor:
    """3D IoU as Waymo defines it: BEV intersection area times z overlap, over the union
    volume. Arguments and result as :func:`box_iou_bev`."""
    return _box_iou(a, b, "3d", aligned)
