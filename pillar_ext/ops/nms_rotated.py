"""``nms_rotated`` and ``batched_nms_rotated``: greedy non-maximum suppression of rotated boxes."""

from __future__ import annotations

import torch

from .._loader import use_compiled
from ..reference.nms_rotated import nms_rotated_reference
from ._checks import FLOAT_DTYPES, INDEX_DTYPES, check_length, check_same_device, check_tensor, geometry_dtype

IOU_TYPES = ("bev", "3d")


def _nms(boxes, scores, labels, iou_threshold, iou_type, max_output):
    check_tensor("boxes", boxes, dims=2, dtypes=FLOAT_DTYPES, last=7)
    check_tensor("scores", scores, dims=1, dtypes=FLOAT_DTYPES)
    check_length("scores", scores, boxes.shape[0], "boxes")
    if labels is not None:
        check_tensor("labels", labels, dims=1, dtypes=INDEX_DTYPES)
        check_length("labels", labels, boxes.shape[0], "boxes")
        check_same_device(boxes=boxes, scores=scores, labels=labels)
        labels = labels.long()
    else:
        check_same_device(boxes=boxes, scores=scores)
    if iou_type not in IOU_TYPES:
        raise ValueError(f"iou_type must be one of {IOU_TYPES}, got {iou_type!r}")
    threshold = float(iou_threshold)
    if not threshold == threshold:  # NaN
        raise ValueError("iou_threshold must be a number, got NaN")
    if max_output is not None and (not isinstance(max_output, int) or max_output < 0):
        raise ValueError(f"max_output must be a non-negative int or None, got {max_output!r}")
    boxes, scores = geometry_dtype(boxes), geometry_dtype(scores)
    if use_compiled("nms_rotated", boxes.device):
        keep = torch.ops.pillar_ext.nms_rotated(boxes, scores, labels, threshold, iou_type)
    else:
        keep = nms_rotated_reference(boxes, scores, threshold, iou_type, labels)
    return keep if max_output is None else keep[:max_output]


def nms_rotated(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    iou_type: str = "3d",
    max_output: int | None = None,
) -> torch.Tensor:
    """Greedy NMS of rotated boxes.

    Args:
        boxes: ``[N, 7]`` boxes ``(x, y, z, l, w, h, heading)``.
        scores: ``[N]`` scores; boxes are visited by decreasing score, equal scores lower
            index first.
        iou_threshold: a box is suppressed when its IoU with a kept box is strictly greater.
        iou_type: ``"3d"`` (Waymo 3D IoU) or ``"bev"``.
        max_output: keep at most this many (the highest scoring).

    Returns:
        ``keep`` int64 indices into ``boxes``, in decreasing score order, on the input device.
    """
    return _nms(boxes, scores, None, iou_threshold, iou_type, max_output)


def batched_nms_rotated(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    labels: torch.Tensor,
    iou_threshold: float,
    iou_type: str = "3d",
    max_output: int | None = None,
) -> torch.Tensor:
    """Per-label NMS in one call: boxes of different ``labels [N]`` never suppress each other.
    Otherwise as :func:`nms_rotated`; the result interleaves labels in decreasing score order."""
    return _nms(boxes, scores, labels, iou_threshold, iou_type, max_output)
