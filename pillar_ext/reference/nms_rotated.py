"""Reference of ``nms_rotated``: the textbook greedy loop, with float64 IoU computed lazily."""

from __future__ import annotations

import torch

from .box_iou import box_iou_reference


def nms_rotated_reference(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    iou_type: str = "3d",
    labels: torch.Tensor | None = None,
    max_output: int | None = None,
    padded: bool = False,
) -> torch.Tensor:
    """Greedy NMS: visit boxes by decreasing score (equal scores: lower index first); keep a
    box unless its IoU with an already kept box is strictly greater than ``iou_threshold``.
    With ``labels``, only boxes of the same label suppress each other. Stops after
    ``max_output`` kept boxes. Returns the kept indices (int64, on the input device) in
    visiting order; with ``padded``, in an ``[N]`` tensor with -1 after them.

    With ``padded``, rows with a negative score are padding: never kept, suppressing
    nothing (NaN is not negative).

    Each kept box is compared with the later boxes still alive, in float64 (the IoU of the
    reference :func:`box_iou_reference`) and against the threshold as a float64 number.
    """
    if padded:
        live = torch.nonzero(~(scores < 0)).flatten()
        sub_labels = None if labels is None else labels[live]
        kept = live[nms_rotated_reference(boxes[live], scores[live], iou_threshold, iou_type, sub_labels, max_output)]
        out = torch.full((boxes.shape[0],), -1, dtype=torch.int64, device=boxes.device)
        out[: kept.numel()] = kept
        return out
    n = boxes.shape[0]
    device = boxes.device
    if n == 0 or max_output == 0:
        return torch.zeros((0,), dtype=torch.int64, device=device)
    order = torch.sort(scores, descending=True, stable=True).indices
    sorted_boxes = boxes[order].double()
    sorted_labels = labels[order] if labels is not None else None
    alive = torch.ones(n, dtype=torch.bool)  # on the host: the loop reads it every step
    keep = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        if max_output is not None and len(keep) >= max_output:
            break
        later = torch.nonzero(alive[i + 1 :]).flatten().to(device) + (i + 1)
        if sorted_labels is not None:
            later = later[sorted_labels[later] == sorted_labels[i]]
        if later.numel() == 0:
            continue
        iou = box_iou_reference(
            sorted_boxes[i : i + 1].expand(later.numel(), 7), sorted_boxes[later], iou_type, aligned=True
        )
        alive[later[iou > iou_threshold].cpu()] = False
    kept = torch.tensor(keep, dtype=torch.int64, device=device)
    return order[kept]
