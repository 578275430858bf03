"""Detections and the decoding steps every head shares: score threshold, top-k, rotated NMS
per class with that class's IoU threshold, keep the best.

Per frame: of the (candidate, class) scores, the ``pre_nms_top_k`` (4,096) best that reach
``score_threshold``; their boxes decoded by the head's :class:`~pillar_od.task.box_coder.BoxCoder`;
greedy rotated NMS per class with that class's IoU threshold (paper: 3D IoU 0.7 vehicle,
0.2 pedestrian); the ``max_boxes`` (200) best kept.

With ``decode.box_fusion_iou`` set, each kept box is then replaced by the score-weighted
mean of the candidates that overlap it (:func:`fuse_boxes`): every cell inside an object
predicts it, the best-scoring cell is often not the best-placed one, and the mean of the
cluster is placed better than any one member (docs/results.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch

import pillar_ext

from ..config import ClassConfig, DecodeConfig
from ..devices import device_constant
from ..geometry import wrap_angle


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

    def to(self, device: torch.device | str) -> Detections:
        return replace(self, **{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    @staticmethod
    def empty(device: torch.device | str | None = None) -> Detections:
        return Detections(
            boxes=torch.zeros(0, 7, device=device),
            scores=torch.zeros(0, device=device),
            labels=torch.zeros(0, dtype=torch.int64, device=device),
        )


def top_candidates(
    scores: torch.Tensor, num_classes: int, config: DecodeConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The best (candidate, class) pairs of one frame.

    Args:
        scores: ``[C * K]`` probabilities, index = candidate * K + class.

    Returns:
        ``(values [T], candidate [T], class_index [T])``, best first, at most
        ``pre_nms_top_k`` and all at least ``score_threshold``.
    """
    top = min(config.pre_nms_top_k, scores.numel())
    values, index = torch.topk(scores, top, sorted=True)
    keep = values >= config.score_threshold
    values, index = values[keep], index[keep]
    return values, index // num_classes, index % num_classes


def nms_per_class(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    class_index: torch.Tensor,
    classes: tuple[ClassConfig, ...],
    config: DecodeConfig,
) -> Detections:
    """Greedy rotated NMS within each class (its ``nms_iou``), then the ``max_boxes`` best.

    Args:
        boxes: ``[T, 7]`` decoded candidates; ``scores [T]``; ``class_index [T]`` into
            ``classes``.
    """
    kept = []
    if config.box_fusion_iou is not None:
        boxes = boxes.clone()  # fused boxes are written over the kept ones
    for i, c in enumerate(classes):
        mine = torch.nonzero(class_index == i).squeeze(1)
        if mine.numel() == 0:
            continue
        assert c.nms_iou is not None  # ClassConfig fills it
        order = pillar_ext.nms_rotated(
            boxes[mine], scores[mine], c.nms_iou, iou_type=config.nms_iou_type, max_output=config.max_boxes
        )
        if config.box_fusion_iou is not None:
            boxes[mine[order]] = fuse_boxes(boxes[mine], scores[mine], order, config.box_fusion_iou)
        kept.append(mine[order])
    if not kept:
        return Detections.empty(scores.device)
    chosen = torch.cat(kept)
    if len(kept) > 1:
        chosen = chosen[torch.argsort(scores[chosen], descending=True, stable=True)]
    chosen = chosen[: config.max_boxes]
    type_ids = device_constant([c.type_id for c in classes], torch.int64, scores.device)
    return Detections(boxes=boxes[chosen], scores=scores[chosen], labels=type_ids[class_index[chosen]])


def fuse_boxes(
    candidates: torch.Tensor, scores: torch.Tensor, kept: torch.Tensor, iou_threshold: float
) -> torch.Tensor:
    """Weighted box fusion of one class's NMS output.

    Each candidate joins the best-scoring kept box whose BEV IoU with it is at least
    ``iou_threshold`` (a kept box always joins itself); a kept box becomes the mean of its
    members weighted by their scores: centre and size averaged, the heading averaged as
    offsets from the kept box's own heading modulo pi (members pointing the other way count
    with their axis, so the kept box's direction stays).

    Args:
        candidates: ``[T, 7]`` boxes; ``scores [T]`` in [0, 1].
        kept: ``[K]`` int64 indices into ``candidates`` of the boxes NMS kept, best first.

    Returns:
        ``[K, 7]`` the fused boxes, in the order of ``kept``.
    """
    k = kept.numel()
    anchor = candidates[kept]
    if k == 0:
        return anchor
    close = pillar_ext.box_iou_bev(anchor, candidates) >= iou_threshold  # [K, T]
    owner = close.to(torch.uint8).argmax(dim=0)  # the first (best) kept box overlapping each
    owner[kept] = torch.arange(k, device=kept.device)
    member = close.any(dim=0)
    member[kept] = True
    owner, weight, boxes = owner[member], scores[member].float(), candidates[member].float()
    total = torch.zeros(k, device=boxes.device).index_add_(0, owner, weight)
    mean = torch.zeros(k, 6, device=boxes.device).index_add_(0, owner, weight[:, None] * boxes[:, :6])
    offset = wrap_angle(boxes[:, 6] - anchor[owner, 6].float())
    offset = torch.where(offset.abs() > math.pi / 2, offset - torch.sign(offset) * math.pi, offset)
    turn = torch.zeros(k, device=boxes.device).index_add_(0, owner, weight * offset)
    total = total.clamp_min(torch.finfo(torch.float32).tiny)
    heading = wrap_angle(anchor[:, 6].float() + turn / total)
    return torch.cat([mean / total[:, None], heading[:, None]], dim=1).to(candidates.dtype)
