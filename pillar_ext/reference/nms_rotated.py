"""Reference of ``nms_rotated``: the textbook greedy loop over a dense IoU matrix."""

from __future__ import annotations

import torch

from .box_iou import box_iou_reference


def nms_rotated_reference(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    iou_type: str = "3d",
    labels: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy NMS: visit boxes by decreasing score (equal scores: lower index first); keep a
    box unless its IoU with an already kept box is strictly greater than ``iou_threshold``.
    With ``labels``, only boxes of the same label suppress each other. Returns the kept
    indices (int64, on the input device) in visiting order.
    """
    n = boxes.shape[0]
    if n == 0:
        return torch.zeros((0,), dtype=torch.int64, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices
    sorted_boxes = boxes[order]
    over = box_iou_reference(sorted_boxes, sorted_boxes, iou_type) > iou_threshold
    if labels is not None:
        sorted_labels = labels[order]
        over &= sorted_labels[:, None] == sorted_labels[None, :]
    over = over.cpu()
    suppressed = torch.zeros(n, dtype=torch.bool)
    keep = []
    for i in range(n):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= over[i]
    kept = torch.tensor(keep, dtype=torch.int64, device=boxes.device)
    return order[kept]
