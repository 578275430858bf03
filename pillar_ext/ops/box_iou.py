"""``box_iou_bev`` and ``box_iou_3d``: rotated-box overlap."""

from __future__ import annotations

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.box_iou import box_iou_reference
from ._checks import FLOAT_DTYPES, check_same_device, check_tensor, geometry_dtype, register_geometry_autocast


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
        ``[N, M]`` (``[N]`` when aligned) in [0, 1]: intersection area over union area.
        float32 for float32 and half inputs (geometry always runs in float32 or better, also
        under autocast), float64 when either input is float64. Boxes with a non-positive
        size (l, w or h) or a non-finite value overlap nothing (IoU 0, never NaN); boxes that
        only touch give 0. The result is symmetric: ``iou(a, b) == iou(b, a).T`` exactly.

    Accuracy (float32): within 1e-4 of exact polygon geometry for centres within +-500 m
    and sizes 0.05-30 m (measured: below 1e-6); identical boxes give 1 at any heading and
    position. The compiled CPU and CUDA kernels give the same bits.
    """
    return _box_iou(a, b, "bev", aligned)


def box_iou_3d(a: torch.Tensor, b: torch.Tensor, aligned: bool = False) -> torch.Tensor:
    """3D IoU as Waymo defines it: BEV intersection area times z overlap, over the union
    volume. Boxes without z overlap (including touching faces) give 0. Arguments, result
    and guarantees as :func:`box_iou_bev`."""
    return _box_iou(a, b, "3d", aligned)


if _loader.LOADED:

    @torch.library.register_fake("pillar_ext::box_iou")
    def _box_iou_fake(a, b, iou_type, aligned):
        torch._check(a.dim() == 2 and b.dim() == 2, lambda: "a and b must be [N, 7] and [M, 7]")
        if aligned:
            torch._check(a.shape[0] == b.shape[0], lambda: "aligned=True needs as many rows in b as in a")
            return a.new_empty((a.shape[0],))
        return a.new_empty((a.shape[0], b.shape[0]))

    register_geometry_autocast("pillar_ext::box_iou")
