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

The padded variants (:func:`padded_top_candidates`, :func:`padded_nms_per_class`,
:class:`PaddedDetections`) give the same detections with shapes fixed by the configuration
alone and no read-back to the host: the candidates below the score threshold stay in place
as invalid rows, the NMS returns its kept indices in a ``[T]`` buffer padded with -1, and
every frame's result is ``max_boxes`` rows of which the first ``count`` are real. That is
what a CUDA graph of the whole frame needs (``Detector(capacity=..., cuda_graph=True)``).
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


#: One frame of padded detections: ``(boxes [M, 7], scores [M], labels [M], count [])``.
PaddedFrame = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


@dataclass
class PaddedDetections:
    """The detections of a batch in fixed-size tensors, best first per frame: row ``d`` of
    frame ``b`` is real when ``d < count[b]``; padding rows hold zeros and label -1.

    Attributes:
        boxes: ``[B, M, 7]`` float32, ``M = decode.max_boxes`` (or fewer candidates).
        scores: ``[B, M]`` float32.
        labels: ``[B, M]`` int64 Waymo type ids.
        count: ``[B]`` int64 real rows per frame.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    count: torch.Tensor

    @staticmethod
    def stack(frames: list[PaddedFrame]) -> PaddedDetections:
        """From one ``(boxes [M, 7], scores [M], labels [M], count [])`` per frame."""
        boxes, scores, labels, count = (torch.stack(column) for column in zip(*frames))
        return PaddedDetections(boxes, scores, labels, count)

    def frames(self) -> list[Detections]:
        """One :class:`Detections` per frame, copies of the real rows (one read of ``count``
        to the host)."""
        return [
            Detections(self.boxes[b, :n].clone(), self.scores[b, :n].clone(), self.labels[b, :n].clone())
            for b, n in enumerate(self.count.tolist())
        ]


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


def padded_top_candidates(
    scores: torch.Tensor, num_classes: int, config: DecodeConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`top_candidates` with a static shape: ``(values [T], candidate [T], class_index
    [T], valid [T] bool)``, ``T = min(pre_nms_top_k, C * K)``, best first; the rows below
    ``score_threshold`` are kept and marked invalid (they are the last ones)."""
    top = min(config.pre_nms_top_k, scores.numel())
    values, index = torch.topk(scores, top, sorted=True)
    return values, index // num_classes, index % num_classes, values >= config.score_threshold


def padded_nms_per_class(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    class_index: torch.Tensor,
    valid: torch.Tensor,
    classes: tuple[ClassConfig, ...],
    config: DecodeConfig,
) -> PaddedFrame:
    """:func:`nms_per_class` with static shapes and no host read-back, for the candidates of
    :func:`padded_top_candidates` (``boxes [T, 7]``, ``scores [T]`` best first,
    ``class_index [T]``, ``valid [T]``). Returns ``(boxes [M, 7], scores [M], labels [M],
    count [])``, ``M = min(max_boxes, T)``, the first ``count`` rows real.

    The same boxes as :func:`nms_per_class` on the valid rows: each class's NMS runs over all
    T candidates with the scores of the other rows (other classes, invalid) set to -1, which
    the padded op treats as padding: the greedy pass visits the class's own rows only, in
    the order :func:`nms_per_class` visits them, computes no IoU of the others (on CUDA its
    mask skips their tiles), and stops at ``max_boxes`` kept rows like
    :func:`nms_per_class`. Equal scores are ordered as :func:`nms_per_class` orders them:
    class first, then candidate order.
    """
    t = boxes.shape[0]
    fusion_iou = config.box_fusion_iou
    kept = torch.zeros(t + 1, dtype=torch.bool, device=boxes.device)  # row t: a sink for padding
    fused = boxes if fusion_iou is None else torch.cat([boxes, boxes.new_zeros((1, 7))])
    for i, c in enumerate(classes):
        assert c.nms_iou is not None  # ClassConfig fills it
        members = valid & (class_index == i)
        # Scores in [0, 1]: -1 sends every other row behind the class's own.
        order = pillar_ext.nms_rotated(
            boxes,
            torch.where(members, scores, -1.0),
            c.nms_iou,
            iou_type=config.nms_iou_type,
            max_output=config.max_boxes,
            padded=True,
        )
        position = order.clamp(min=0)
        mine = (order >= 0) & members[position]
        slot = torch.where(mine, position, t)
        kept.index_fill_(0, slot, True)  # (kept[slot] = True copies a host scalar: no graph capture)
        if fusion_iou is not None:
            fused = padded_fuse_boxes(fused, boxes, scores, members, position, mine, fusion_iou, config.max_boxes)
    kept = kept[:t]
    m = min(config.max_boxes, t)
    ranked = torch.where(kept, scores, -1.0)
    by_class = torch.argsort(class_index, stable=True)
    order = by_class[torch.sort(ranked[by_class], descending=True, stable=True).indices[:m]]
    count = kept.sum().clamp(max=m)
    real = torch.arange(m, device=boxes.device) < count
    type_ids = device_constant([c.type_id for c in classes], torch.int64, scores.device)
    return (
        torch.where(real[:, None], fused[order], 0.0),
        torch.where(real, scores[order], 0.0),
        torch.where(real, type_ids[class_index[order]], -1),
        count,
    )


def padded_fuse_boxes(
    out: torch.Tensor,
    candidates: torch.Tensor,
    scores: torch.Tensor,
    members: torch.Tensor,
    position: torch.Tensor,
    mine: torch.Tensor,
    iou_threshold: float,
    max_boxes: int,
) -> torch.Tensor:
    """:func:`fuse_boxes` of one class with static shapes; returns ``out [T + 1, 7]`` (the
    boxes so far, row T a sink) with the class's kept boxes replaced by their fused boxes.

    Args:
        candidates: ``[T, 7]`` every candidate; ``scores [T]``.
        members: ``[T]`` bool, the candidates of the class that count (valid).
        position: ``[T]`` candidate index of each NMS output slot, in NMS order.
        mine: ``[T]`` bool, the slots that are the class's kept boxes (at most ``max_boxes``).
        iou_threshold: ``decode.box_fusion_iou``.
    """
    t, m = candidates.shape[0], max_boxes
    # The kept boxes compacted into m rows in NMS order (row m: a sink for the other slots).
    row = torch.where(mine, torch.cumsum(mine, 0) - 1, m)
    anchor_index = torch.zeros(m + 1, dtype=torch.int64, device=candidates.device).index_put_((row,), position)[:m]
    anchor_ok = torch.zeros(m + 1, dtype=torch.bool, device=candidates.device).index_put_((row,), mine)[:m]
    anchor = candidates[anchor_index]
    iou = pillar_ext.box_iou_bev(anchor, candidates)
    close = (iou >= iou_threshold) & anchor_ok[:, None] & members[None, :]  # [m, T]
    slot = torch.where(anchor_ok, anchor_index, t)
    # The first (best) kept box overlapping each candidate; entry T: a sink.
    owner = torch.cat([close.to(torch.uint8).argmax(dim=0), close.new_zeros(1, dtype=torch.int64)])
    owner[slot] = torch.arange(m, device=candidates.device)  # a kept box owns itself
    owner = owner[:t]
    is_anchor = torch.zeros(t + 1, dtype=torch.bool, device=candidates.device)
    is_anchor.index_fill_(0, slot, True)
    member = close.any(dim=0) | is_anchor[:t]
    # Non-members weigh 0 (and their values are zeroed, so that no inf or NaN leaks in).
    weight = torch.where(member, scores.float(), 0.0)
    values = torch.where(member[:, None], candidates.float(), 0.0)
    result = _weighted_means(anchor, owner, weight, values).to(out.dtype)
    out = out.clone()
    out[slot] = result
    return out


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
    return _weighted_means(anchor, owner, weight, boxes).to(candidates.dtype)


def _weighted_means(
    anchor: torch.Tensor, owner: torch.Tensor, weight: torch.Tensor, boxes: torch.Tensor
) -> torch.Tensor:
    """``[K, 7]`` float32 the fused box of each of the ``anchor [K, 7]`` kept boxes: the
    ``weight [M]``-weighted mean of the ``boxes [M, 7]`` it owns (``owner [M]`` in [0, K)),
    the heading as offsets from the anchor's own modulo pi (see :func:`fuse_boxes`)."""
    k = anchor.shape[0]
    total = torch.zeros(k, device=boxes.device).index_add_(0, owner, weight)
    mean = torch.zeros(k, 6, device=boxes.device).index_add_(0, owner, weight[:, None] * boxes[:, :6])
    offset = wrap_angle(boxes[:, 6] - anchor[owner, 6].float())
    offset = torch.where(offset.abs() > math.pi / 2, offset - torch.sign(offset) * math.pi, offset)
    turn = torch.zeros(k, device=boxes.device).index_add_(0, owner, weight * offset)
    total = total.clamp_min(torch.finfo(torch.float32).tiny)
    heading = wrap_angle(anchor[:, 6].float() + turn / total)
    return torch.cat([mean / total[:, None], heading[:, None]], dim=1)
