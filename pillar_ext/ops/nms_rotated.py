"""``nms_rotated`` and ``batched_nms_rotated``: greedy non-maximum suppression of rotated boxes."""

from __future__ import annotations

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.nms_rotated import nms_rotated_reference
from ._checks import (
    FLOAT_DTYPES,
    INDEX_DTYPES,
    check_length,
    check_same_device,
    check_tensor,
    geometry_dtype,
    register_geometry_autocast,
)

IOU_TYPES = ("bev", "3d")


def _nms(boxes, scores, labels, iou_threshold, iou_type, max_output, padded):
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
    if max_output is not None and (isinstance(max_output, bool) or not isinstance(max_output, int) or max_output < 0):
        raise ValueError(f"max_output must be a non-negative int or None, got {max_output!r}")
    boxes = geometry_dtype(boxes)
    scores = geometry_dtype(scores)
    op = "nms_rotated_padded" if padded else "nms_rotated"
    if use_compiled(op, boxes.device):
        limit = -1 if max_output is None else max_output
        return getattr(torch.ops.pillar_ext, op)(boxes, scores, labels, threshold, iou_type, limit)
    return nms_rotated_reference(boxes, scores, threshold, iou_type, labels, max_output, padded=padded)


def nms_rotated(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    iou_type: str = "3d",
    max_output: int | None = None,
    padded: bool = False,
) -> torch.Tensor:
    """Greedy NMS of rotated boxes.

    Args:
        boxes: ``[N, 7]`` boxes ``(x, y, z, l, w, h, heading)`` (see :func:`box_iou_bev`).
        scores: ``[N]`` scores; boxes are visited by decreasing score, equal scores lower
            index first (NaN scores sort first, as in ``torch.sort``).
        iou_threshold: a box is suppressed when its IoU with a kept box is strictly greater
            (so 1.0 keeps every box and a negative value keeps one per label).
        iou_type: ``"3d"`` (Waymo 3D IoU, :func:`box_iou_3d`) or ``"bev"``.
        max_output: keep at most this many (the highest scoring); the greedy pass stops
            there.
        padded: return a result of static shape ``[N]``: the kept indices first, then -1.
            Nothing is read back to the host (on CUDA the kept count stays on the device),
            so the call can be captured in a CUDA graph and traced with static shapes.
            Rows with a negative score are then padding: never kept and suppressing
            nothing, and no IoU of theirs is computed (NaN is not negative). A caller with
            a fixed number of candidate slots marks the empty ones with score -1.

    Returns:
        ``keep``: int64 indices into ``boxes``, in decreasing score order, on the input
        device; empty for N = 0. The IoU is :func:`box_iou_3d` / :func:`box_iou_bev` in
        float32 (float64 for float64 boxes), the same bits on CPU and CUDA, so both devices
        keep the same boxes. On CUDA the suppression mask and the greedy pass stay on the
        device; only the number of kept boxes is read back (one synchronisation). CUDA
        takes up to 360,448 boxes (the mask needs N^2 / 8 bytes).
    """
    return _nms(boxes, scores, None, iou_threshold, iou_type, max_output, padded)


def batched_nms_rotated(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    labels: torch.Tensor,
    iou_threshold: float,
    iou_type: str = "3d",
    max_output: int | None = None,
    padded: bool = False,
) -> torch.Tensor:
    """Per-label NMS in one call: boxes of different ``labels [N]`` (int64 or int32) never
    suppress each other. Otherwise as :func:`nms_rotated`; the result interleaves labels in
    decreasing score order and ``max_output`` bounds the total."""
    return _nms(boxes, scores, labels, iou_threshold, iou_type, max_output, padded)


if _loader.LOADED:

    @torch.library.register_fake("pillar_ext::nms_rotated")
    def _nms_rotated_fake(boxes, scores, labels, iou_threshold, iou_type, max_output=-1):
        torch._check(boxes.dim() == 2, lambda: "boxes must be [N, 7]")
        # How many boxes survive depends on the values: a data-dependent size.
        kept = torch.library.get_ctx().new_dynamic_size()
        return boxes.new_empty((kept,), dtype=torch.int64)

    register_geometry_autocast("pillar_ext::nms_rotated")

if _loader.LOADED and hasattr(torch.ops.pillar_ext, "nms_rotated_padded"):
    # (A library built before the padded op existed lacks it: its wrapper runs the reference.)

    @torch.library.register_fake("pillar_ext::nms_rotated_padded")
    def _nms_rotated_padded_fake(boxes, scores, labels, iou_threshold, iou_type, max_output=-1):
        torch._check(boxes.dim() == 2, lambda: "boxes must be [N, 7]")
        return boxes.new_empty((boxes.shape[0],), dtype=torch.int64)

    register_geometry_autocast("pillar_ext::nms_rotated_padded")
