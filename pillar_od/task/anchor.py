"""The anchor head of PointPillars and MVF (the paper's Table 3 first row, Table 1's
baselines): every output cell holds, per class, two anchors, and each anchor predicts a
score and a box relative to itself.

**Anchors.** Per output cell and class k, :data:`ANCHOR_HEADINGS` (0 and 90 degrees) boxes
of the class prior's size ``(l_p, w_p, h_p)`` at the cell centre and the prior's centre
height ``z_p``. Anchor index ``((r * W + c) * K + k) * A + a`` (A = 2), the same order as
the head's output channels ``k * A + a`` at cell (r, c).

**Matching** (per frame, per class, against that frame's boxes of the class only; computed
for the whole batch at once, :func:`assign_anchor_targets`), by
rotated BEV IoU (``pillar_ext.box_iou_bev``) with the class's ``ClassConfig.anchor_iou =
(positive, negative)`` (0.6 / 0.45 vehicle, 0.5 / 0.35 pedestrian and cyclist, as
PointPillars):

- positive: IoU >= positive with a learnable box (the box of highest IoU owns it), or the
  anchor of highest IoU with a learnable box when that IoU is > 0 (every box gets at least
  one anchor however small, unless that anchor is already positive for another box; when
  two boxes share a best anchor, the one of higher IoU owns it);
- negative: IoU < negative with every learnable box of its class;
- ignored (weight 0 in the classification loss, no regression): the rest, and anchors that
  are not positive but overlap a box that is not learnt (fewer than ``loss.min_box_points``
  points) with IoU >= negative, or whose centre lies in an ignore region of the frame
  (``Frame.ignore_boxes``, BEV test).

**Regression.** SECOND's residuals through the shared :class:`BoxCoder`
(:meth:`~pillar_od.task.box_coder.BoxCoder.encode_rows`): offsets relative to the anchor's
centre over the anchor's BEV diagonal (``model.head.position_scale``), log sizes over the
anchor's size, and the heading as the configured heading form
(``model.head.heading``) of the residual ``theta - theta_anchor``. With the default
``sincos`` form this keeps the direction (front vs back) in the regression itself, so no
separate direction classifier is needed (SECOND regresses ``sin(theta - theta_a)`` and adds
one because its sine residual forgets the direction).

**Loss.** Focal loss over the ``K x A`` channels of every anchor not ignored, SmoothL1 on
the positives' residuals, both divided by the number of positive anchors.

**Decoding.** Sigmoid score per anchor, top-k, boxes decoded against their anchors, NMS per
class (:mod:`pillar_od.task.decode`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

import pillar_ext

from ..config import Config, ModelConfig
from ..data.frame import Batch
from .base import ClassTable, DetectionTask, HeadInputs, LossTerms, Targets, box_coder
from .box_coder import BoxCoder, Reference
from .decode import (
    Detections,
    PaddedDetections,
    PaddedFrame,
    nms_per_class,
    padded_nms_per_class,
    padded_top_candidates,
    top_candidates,
)
from .pillar import ConvBranch, init_prediction_layers, lifted_boxes, lifted_points

if TYPE_CHECKING:
    from ..model.views import Grid

# The anchors' headings at every cell, radians (PointPillars, MVF: 0 and 90 degrees).
ANCHOR_HEADINGS = (0.0, math.pi / 2)


@dataclass
class AnchorOutput:
    """Dense per-anchor predictions on the output grid.

    Attributes:
        cls_logits: ``[B, K * A, H, W]`` logits, channel ``k * A + a`` for the anchor of class
            k and heading ``ANCHOR_HEADINGS[a]``.
        box_regression: ``[B, K * A * R, H, W]`` residuals, channels ``(k * A + a) * R`` to
            ``(k * A + a + 1) * R`` for that anchor (R = :attr:`BoxCoder.channels`).
        grid: the output grid in metres (x along columns, y along rows).
    """

    cls_logits: torch.Tensor
    box_regression: torch.Tensor
    grid: Grid


def make_anchors(grid: Grid, priors: torch.Tensor, device: torch.device | str | None = None) -> torch.Tensor:
    """``[H * W * K * A, 7]`` float32 anchors of ``grid`` for class ``priors [K, 4]``
    ``(l_p, w_p, h_p, z_p)``, index ``((r * W + c) * K + k) * A + a`` (see the module)."""
    centers = grid.cell_centers(device=device)  # [HW, 2]
    priors = priors.to(device=device, dtype=torch.float32)
    hw, k, a = centers.shape[0], priors.shape[0], len(ANCHOR_HEADINGS)
    headings = torch.tensor(ANCHOR_HEADINGS, device=device, dtype=torch.float32)
    return torch.cat(
        [
            centers[:, None, None, :].expand(hw, k, a, 2),
            priors[None, :, None, 3:4].expand(hw, k, a, 1),
            priors[None, :, None, :3].expand(hw, k, a, 3),
            headings[None, None, :, None].expand(hw, k, a, 1),
        ],
        dim=3,
    ).reshape(-1, 7)


class AnchorHead(nn.Module):
    """``[B, in, H, W]`` -> :class:`AnchorOutput` (K x A logits and residuals per cell)."""

    def __init__(self, model: ModelConfig, in_channels: int):
        super().__init__()
        head, anchors = model.head, len(model.classes) * len(ANCHOR_HEADINGS)
        self.cls = ConvBranch(in_channels, head.width, head.layers, anchors)
        self.reg = ConvBranch(in_channels, head.width, head.layers, anchors * box_coder(model).channels)
        init_prediction_layers(self.cls.output, self.reg.output)

    def forward(self, features: torch.Tensor, inputs: HeadInputs) -> AnchorOutput:
        return AnchorOutput(self.cls(features), self.reg(features), inputs.grid)


@dataclass
class AnchorTargets(Targets):
    """Targets of one batch's anchors (``[B, H * W * K * A]`` in anchor order).

    Attributes:
        cls: ``[B, N_a]`` float 1 for positive anchors, 0 otherwise.
        cls_weight: ``[B, N_a]`` float 1 where the anchor counts in the classification loss
            (positive or negative), 0 where it is ignored.
        positive_index: ``[P]`` int64 flat index ``b * N_a + anchor`` of positive anchors.
        reg: ``[P, R]`` float residuals of their boxes (``BoxCoder.encode_rows``).
        boxes: ``[P, 7]`` the ground-truth box each positive anchor regresses.
    """


def near_pairs(
    anchors: torch.Tensor, boxes: torch.Tensor, box_class: torch.Tensor, num_classes: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every (anchor, box) pair of one class whose BEV circumcircles overlap, with its
    rotated BEV IoU; every other pair of the class has IoU 0 exactly. So a 256 x 256 map of
    anchors costs an IoU per anchor near a box, not per anchor and box.

    Args:
        anchors: ``[H * W * K * A, 7]`` (:func:`make_anchors`).
        boxes: ``[M, 7]``; ``box_class [M]`` their class index (-1: no anchors of theirs).

    Returns:
        ``(anchor [P], box [P], iou [P])``: anchor index, box index and IoU of each pair,
        ordered by box, then anchor.
    """
    a = len(ANCHOR_HEADINGS)
    cells = anchors[:: num_classes * a, :2]  # [HW, 2] the anchors of a cell share its centre
    radius_anchor = 0.5 * torch.hypot(anchors[: num_classes * a : a, 3], anchors[: num_classes * a : a, 4])  # [K]
    radius_box = 0.5 * torch.hypot(boxes[:, 3], boxes[:, 4])
    reach = radius_anchor[box_class.clamp(min=0)] + radius_box  # [M]
    distance = torch.cdist(boxes[:, :2], cells, compute_mode="donot_use_mm_for_euclid_dist")
    near = (distance < reach[:, None]) & (box_class >= 0)[:, None]  # [M, HW]
    box, cell = torch.nonzero(near).unbind(1)
    # Each (box, cell) pair is one pair per heading with the anchors of the box's class there.
    first = (cell * num_classes + box_class[box]) * a
    anchor = (first[:, None] + torch.arange(a, device=first.device)).reshape(-1)
    box = box.repeat_interleave(a)
    iou = pillar_ext.box_iou_bev(anchors[anchor], boxes[box], aligned=True)
    return anchor, box, iou


def _scatter_max(size: int, index: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``[size]`` the largest of ``values`` at each index, 0 where none is larger."""
    out = values.new_zeros(size)
    return out.scatter_reduce_(0, index, values, "amax")


def _scatter_first(size: int, index: torch.Tensor, candidate: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """``[size]`` int64 the smallest ``candidate`` among the ``hit`` entries at each index
    (ties of a maximum go to the lowest index, as ``max(dim)`` does), ``-1`` where none."""
    none = torch.iinfo(torch.int64).max
    out = torch.full((size,), none, dtype=torch.int64, device=index.device)
    out.scatter_reduce_(0, index, torch.where(hit, candidate, none), "amin")
    return torch.where(out == none, -1, out)


def assign_anchor_targets(
    batch: Batch, anchors: torch.Tensor, classes: ClassTable, coder: BoxCoder, min_box_points: int = 1
) -> AnchorTargets:
    """Targets of ``batch``'s ground truth for ``anchors [N_a, 7]`` (:func:`make_anchors`
    of the output grid); see the module docstring for the rules.

    Every frame and class at once over the sparse (anchor, box) pairs of
    :func:`near_pairs`: per-anchor and per-box maxima are scatter reductions, so the only
    host synchronisations are the counts of pairs and of positives."""
    device = batch.boxes.device
    anchors = anchors.to(device)
    boxes = batch.boxes.float()
    k, a = len(classes), len(ANCHOR_HEADINGS)
    n_a, b_count = anchors.shape[0], batch.batch_size
    size = b_count * n_a  # flat anchor index b * N_a + anchor
    box_class = classes.class_index(batch.labels.to(device))
    learnable = (box_class >= 0) & (batch.num_points.to(device) >= min_box_points)
    box_batch = batch.box_batch.to(device)

    anchor, box, iou = near_pairs(anchors, boxes, box_class, k)
    flat = box_batch[box] * n_a + anchor
    learnt = learnable[box]
    learnt_iou = iou * learnt  # boxes that are not learnt never match
    # Each anchor's best learnable box (positive at the class's threshold) ...
    best_iou = _scatter_max(size, flat, learnt_iou)
    best_box = _scatter_first(size, flat, box, learnt & (learnt_iou == best_iou[flat]))
    thresholds = classes.anchor_iou(device)  # [K, 2]
    anchor_class = torch.arange(size, device=device) // a % k
    positive_iou, negative_iou = thresholds[anchor_class, 0], thresholds[anchor_class, 1]
    owner = torch.where(best_iou >= positive_iou, best_box, -1)
    # ... and each learnable box's best anchor, which it claims when that anchor is not
    # positive already; of several boxes claiming one anchor, the one of highest IoU wins.
    box_best_iou = _scatter_max(boxes.shape[0], box, learnt_iou)
    box_best = _scatter_first(boxes.shape[0], box, flat, learnt & (learnt_iou == box_best_iou[box]))
    claims = learnable & (box_best_iou > 0)
    claimed = torch.where(claims, box_best, size)  # the spare slot `size` for the rest
    claim_iou = _scatter_max(size + 1, claimed, box_best_iou)
    everyone = torch.arange(boxes.shape[0], device=device)
    claim_box = _scatter_first(size + 1, claimed, everyone, claims & (box_best_iou == claim_iou[claimed]))[:size]
    owner = torch.where((owner < 0) & (claim_iou[:size] > 0), claim_box, owner)
    positive = owner >= 0
    # Ignored: neither positive nor clearly negative, or overlapping a box that is not learnt;
    # only where the frame has boxes of the anchor's class (as matching a frame's class does).
    unlearnt_iou = _scatter_max(size, flat, iou * ~learnt)
    has_boxes = torch.zeros(b_count * k + 1, dtype=torch.bool, device=device)  # + a spare slot
    has_boxes.index_fill_(0, torch.where(box_class >= 0, box_batch * k + box_class, b_count * k), True)
    frame_of_anchor = torch.arange(size, device=device) // n_a
    ignored = ~positive & ((best_iou >= negative_iou) | ((unlearnt_iou > 0) & (unlearnt_iou >= negative_iou)))
    ignored &= has_boxes[frame_of_anchor * k + anchor_class]
    cls_weight = torch.where(ignored, 0.0, 1.0)
    cls = positive.float()
    if batch.ignore_boxes.shape[0]:
        regions = batch.ignore_boxes.to(device).float()
        region_frame = batch.ignore_box_batch.to(device)
        cell_count = n_a // (k * a)
        cells = anchors[:: k * a, :2].repeat(b_count, 1)
        lifted = lifted_points(cells, torch.arange(b_count, device=device).repeat_interleave(cell_count))
        in_region = pillar_ext.points_in_boxes(lifted, lifted_boxes(regions, region_frame), bev_only=False) >= 0
        in_region = in_region.repeat_interleave(k * a)  # every anchor of the cell
        cls_weight = torch.where(in_region & ~positive, 0.0, cls_weight)

    positive_index = torch.nonzero(positive).squeeze(1)
    # Ordered by frame, class, then anchor (the order matching one frame and class at a time gives).
    order = torch.argsort((positive_index // n_a * k + anchor_class[positive_index]) * size + positive_index)
    positive_index = positive_index[order]
    owner_boxes = boxes[owner[positive_index]]
    reg = coder.encode_rows(owner_boxes, anchor_reference(anchors[positive_index % n_a]))
    return AnchorTargets(
        cls=cls.view(b_count, n_a),
        cls_weight=cls_weight.view(b_count, n_a),
        positive_index=positive_index,
        reg=reg,
        boxes=owner_boxes,
    )


def anchor_reference(anchors: torch.Tensor) -> Reference:
    """The box coder's reference of ``anchors [N, 7]``: their positions, their own sizes and
    centre heights ``(l, w, h, z)`` as the priors, their headings."""
    return Reference(anchors[:, :2], torch.cat([anchors[:, 3:6], anchors[:, 2:3]], dim=1), heading=anchors[:, 6])


class AnchorTask(DetectionTask):
    """Targets, loss and decoding of :class:`AnchorHead`'s output."""

    def __init__(self, config: Config):
        super().__init__(config)
        self._anchors: dict = {}

    def anchors(self, grid: Grid, device: torch.device) -> torch.Tensor:
        """The anchors of ``grid`` (:func:`make_anchors`), built once per grid and device."""
        key = (grid.origin, grid.cell, grid.shape, str(device))
        if key not in self._anchors:
            self._anchors[key] = make_anchors(grid, self.class_table.priors, device)
        return self._anchors[key]

    def targets(self, output: AnchorOutput, batch: Batch) -> AnchorTargets:
        return self.targets_before_forward(batch, output.grid)

    @property
    def targets_known_before_forward(self) -> bool:
        return True

    def targets_before_forward(self, batch: Batch, grid: Grid) -> AnchorTargets:
        """As :meth:`targets`: the anchors depend on the grid alone."""
        anchors = self.anchors(grid, batch.boxes.device)
        return assign_anchor_targets(batch, anchors, self.class_table, self.coder, self.config.loss.min_box_points)

    def _flat(self, output: AnchorOutput) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits [B, N_a], residuals [B, N_a, R])`` in anchor order, float32."""
        b = output.cls_logits.shape[0]
        logits = output.cls_logits.float().permute(0, 2, 3, 1).reshape(b, -1)
        reg = output.box_regression.float().permute(0, 2, 3, 1).reshape(b, logits.shape[1], self.coder.channels)
        return logits, reg

    def loss(self, output: AnchorOutput, batch: Batch, targets: AnchorTargets | None = None) -> LossTerms:
        """The loss of a batch, in float32 whatever the autocast dtype of ``output``."""
        if targets is None:
            targets = self.targets(output, batch)
        logits, reg_map = self._flat(output)
        prediction = reg_map.reshape(-1, self.coder.channels)[targets.positive_index]
        return self.detection_loss(logits, targets.cls_weight, prediction, targets)

    def predict(self, output: AnchorOutput) -> list[Detections]:
        return self._decode_frames(output, padded=False)

    def predict_padded(self, output: AnchorOutput) -> PaddedDetections:
        return PaddedDetections.stack(self._decode_frames(output, padded=True))

    def _decode_frames(self, output: AnchorOutput, padded: bool) -> list:
        anchors = self.anchors(output.grid, output.cls_logits.device)
        logits, reg = self._flat(output)
        return [self.decode_frame(logits[b], reg[b], anchors, padded) for b in range(logits.shape[0])]

    def decode_frame(
        self, logits: torch.Tensor, reg: torch.Tensor, anchors: torch.Tensor, padded: bool = False
    ) -> Detections | PaddedFrame:
        """Detections of one frame from ``logits [N_a]`` and residuals ``reg [N_a, R]`` of
        ``anchors [N_a, 7]``; with ``padded`` the fixed-shape ``(boxes, scores, labels,
        count)`` of :func:`~pillar_od.task.decode.padded_nms_per_class`."""
        k, a = len(self.class_table), len(ANCHOR_HEADINGS)
        decode, classes = self.config.decode, self.config.model.classes
        if padded:
            values, anchor_index, _, valid = padded_top_candidates(torch.sigmoid(logits), 1, decode)
        else:
            values, anchor_index, _ = top_candidates(torch.sigmoid(logits), 1, decode)
        class_index = anchor_index // a % k
        anchor = anchors[anchor_index]
        boxes = self.coder.decode_rows(reg[anchor_index], anchor_reference(anchor))
        if padded:
            return padded_nms_per_class(boxes, values, class_index, valid, classes, decode)
        return nms_per_class(boxes, values, class_index, classes, decode)
