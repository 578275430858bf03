"""From the detector's output maps to boxes: score, top-k, decode, rotated NMS, keep.

Per frame: the sigmoid scores of every (cell, class) pair; the ``pre_nms_top_k`` (4,096)
best that reach ``score_threshold``; their boxes decoded from the regression (inverse of
the targets' encoding); greedy rotated NMS per class with that class's 3D IoU threshold
(paper: 0.7 vehicle, 0.2 pedestrian); the ``max_boxes`` (200) best kept.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

import pillar_ext

from .config import ClassConfig, DecodeConfig
from .model.detector import DetectorOutput
from .targets import decode_boxes, prior_tensors


@dataclass
class Detections:
    """Boxes detected in one frame, best first.

    Attributes:
        boxes: ``[D, 7]`` float32 ``(x, y, z, l, w, h, heading)``.
        scores: ``[D]`` float32 in [0, 1].
        labels: ``[D]`` int64 Waymo type ids (1 vehicle, 2 pedestrian, 3 sign, 4 cyclist).
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor

    def __len__(self) -> int:
        return self.boxes.shape[0]

    def to(self, device) -> "Detections":
        return replace(self, **{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    @staticmethod
    def empty(device=None) -> "Detections":
        return Detections(
            boxes=torch.zeros(0, 7, device=device),
            scores=torch.zeros(0, device=device),
            labels=torch.zeros(0, dtype=torch.int64, device=device),
        )


def decode_frame(
    cls_logits: torch.Tensor,
    box_regression: torch.Tensor,
    centers: torch.Tensor,
    classes: tuple[ClassConfig, ...],
    heading: str,
    config: DecodeConfig,
) -> Detections:
    """Detections of one frame from ``cls_logits [K, H, W]``, ``box_regression [R, H, W]``
    and the output cell ``centers [H * W, 2]`` (metres)."""
    k = cls_logits.shape[0]
    scores = torch.sigmoid(cls_logits.float()).permute(1, 2, 0).reshape(-1)  # index = cell * K + class
    top = min(config.pre_nms_top_k, scores.numel())
    values, index = torch.topk(scores, top, sorted=True)
    keep = values >= config.score_threshold
    values, index = values[keep], index[keep]
    cell, class_index = index // k, index % k
    reg = box_regression.float().permute(1, 2, 0).reshape(-1, box_regression.shape[0])[cell]
    priors = prior_tensors(classes, scores.device)[class_index]
    boxes = decode_boxes(reg, centers[cell], priors, heading)

    kept = []
    for i, c in enumerate(classes):
        mine = torch.nonzero(class_index == i).squeeze(1)
        if mine.numel() == 0:
            continue
        order = pillar_ext.nms_rotated(
            boxes[mine], values[mine], c.nms_iou, iou_type=config.nms_iou_type, max_output=config.max_boxes
        )
        kept.append(mine[order])
    if not kept:
        return Detections.empty(scores.device)
    chosen = torch.cat(kept)
    if len(kept) > 1:
        chosen = chosen[torch.argsort(values[chosen], descending=True, stable=True)]
    chosen = chosen[: config.max_boxes]
    type_ids = torch.tensor([c.type_id for c in classes], device=scores.device)
    return Detections(boxes=boxes[chosen], scores=values[chosen], labels=type_ids[class_index[chosen]])


def decode_output(
    output: DetectorOutput, classes: tuple[ClassConfig, ...], heading: str, config: DecodeConfig
) -> list[Detections]:
    """One :class:`Detections` per frame of the batch."""
    centers = output.grid.cell_centers(device=output.cls_logits.device)
    return [
        decode_frame(output.cls_logits[b], output.box_regression[b], centers, classes, heading, config)
        for b in range(output.cls_logits.shape[0])
    ]
