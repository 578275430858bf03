"""The anchor head of PointPillars and MVF (the paper's Table 3 first row, Table 1's
baselines): every output cell holds, per class, two anchors, and each anchor predicts a
score and a box relative to itself.

**Anchors.** Per output cell and class k, :data:`ANCHOR_HEADINGS` (0 and 90 degrees) boxes
of the class prior's size ``(l_p, w_p, h_p)`` at the cell centre and the prior's centre
height ``z_p``. Anchor index ``((r * W + c) * K + k) * A + a`` (A = 2), the same order as
the head's output channels ``k * A + a`` at cell (r, c).

**Matching** (per frame, per class, against that frame's boxes of the class only), by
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
from .decode import Detections, nms_per_class, top_candidates
from .pillar import ConvBranch, init_prediction_layers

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


def anchor_box_iou(anchors: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """``[N, M]`` rotated BEV IoU of ``anchors [N, 7]`` and ``boxes [M, 7]``, computed only for
    pairs whose BEV circumcircles overlap (the others are 0 exactly), so that a 256 x 256 map
    of anchors costs an IoU per anchor near a box, not per anchor and box."""
    iou = anchors.new_zeros(anchors.shape[0], boxes.shape[0])
    if iou.numel() == 0:
        return iou
    radius_a = 0.5 * torch.hypot(anchors[:, 3], anchors[:, 4])
    radius_b = 0.5 * torch.hypot(boxes[:, 3], boxes[:, 4])
    distance = torch.cdist(anchors[:, :2], boxes[:, :2])
    near = torch.nonzero(distance < radius_a[:, None] + radius_b[None, :])
    if near.numel():
        iou[near[:, 0], near[:, 1]] = pillar_ext.box_iou_bev(anchors[near[:, 0]], boxes[near[:, 1]], aligned=True)
    return iou


def match_anchors(
    iou: torch.Tensor, learnable: torch.Tensor, positive_iou: float, negative_iou: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Matches anchors of one class in one frame to that frame's boxes of the class.

    Args:
        iou: ``[N, M]`` BEV IoU of the anchors and the boxes.
        learnable: ``[M]`` bool: the box is learnt (else it only makes anchors ignored).
        positive_iou, negative_iou: the class's thresholds.

    Returns:
        ``(owner [N], weight [N])``: int64 index of the box a positive anchor regresses, -1
        for the others; float 1 for positive and negative anchors, 0 for ignored ones (see
        the module docstring for the rules).
    """
    n = iou.shape[0]
    owner = torch.full((n,), -1, dtype=torch.int64, device=iou.device)
    weight = torch.ones(n, device=iou.device)
    if iou.shape[1] == 0:
        return owner, weight
    learnt = iou * learnable[None, :]  # boxes that are not learnt never match
    best_iou, best_box = learnt.max(dim=1)
    owner = torch.where(best_iou >= positive_iou, best_box, owner)
    # The best anchor of every learnable box claims it. An anchor already above the positive
    # threshold keeps its box (it has the highest IoU with it); of several boxes claiming the
    # same anchor, the one of highest IoU wins.
    box_best_iou, box_best_anchor = learnt.max(dim=0)
    claims = torch.nonzero(learnable & (box_best_iou > 0)).squeeze(1)
    claim = torch.zeros_like(learnt)
    claim[box_best_anchor[claims], claims] = box_best_iou[claims]
    claim_iou, claim_box = claim.max(dim=1)
    owner = torch.where((owner < 0) & (claim_iou > 0), claim_box, owner)
    positive = owner >= 0
    unlearnt_iou = iou.masked_fill(learnable[None, :], 0.0).amax(dim=1)
    ignored = ~positive & ((best_iou >= negative_iou) | ((unlearnt_iou > 0) & (unlearnt_iou >= negative_iou)))
    weight = torch.where(ignored, 0.0, weight)
    return owner, weight


def assign_anchor_targets(
    batch: Batch, anchors: torch.Tensor, classes: ClassTable, coder: BoxCoder, min_box_points: int = 1
) -> AnchorTargets:
    """Targets of ``batch``'s ground truth for ``anchors [N_a, 7]`` (:func:`make_anchors`
    of the output grid); see the module docstring for the rules."""
    device = batch.boxes.device
    anchors = anchors.to(device)
    boxes = batch.boxes.float()
    k, a = len(classes), len(ANCHOR_HEADINGS)
    n_a = anchors.shape[0]
    anchor_class = torch.arange(n_a, device=device) // a % k
    box_class = classes.class_index(batch.labels.to(device))
    learnable = (box_class >= 0) & (batch.num_points.to(device) >= min_box_points)
    box_batch = batch.box_batch.to(device)
    ignore_boxes, ignore_batch = batch.ignore_boxes.to(device).float(), batch.ignore_box_batch.to(device)
    anchor_centres = torch.cat([anchors[:, :2], torch.zeros_like(anchors[:, :1])], dim=1)

    cls = torch.zeros(batch.batch_size, n_a, device=device)
    cls_weight = torch.ones(batch.batch_size, n_a, device=device)
    positive_indices: list[torch.Tensor] = []
    positive_boxes: list[torch.Tensor] = []
    for b in range(batch.batch_size):
        for c, config in enumerate(classes.classes):
            mine = torch.nonzero(anchor_class == c).squeeze(1)
            in_frame = torch.nonzero((box_batch == b) & (box_class == c)).squeeze(1)
            if in_frame.numel() == 0:
                continue
            iou = anchor_box_iou(anchors[mine], boxes[in_frame])
            assert config.anchor_iou is not None  # filled in ClassConfig.__post_init__
            owner, weight = match_anchors(iou, learnable[in_frame], *config.anchor_iou)
            cls_weight[b, mine] = weight
            positive = torch.nonzero(owner >= 0).squeeze(1)
            cls[b, mine[positive]] = 1.0
            positive_indices.append(b * n_a + mine[positive])
            positive_boxes.append(in_frame[owner[positive]])
        regions = ignore_boxes[ignore_batch == b]
        if regions.numel():
            in_region = pillar_ext.points_in_boxes(anchor_centres, regions, bev_only=True) >= 0
            cls_weight[b] = torch.where(in_region & (cls[b] == 0), 0.0, cls_weight[b])

    if positive_indices:
        positive_index, positive_box = torch.cat(positive_indices), torch.cat(positive_boxes)
    else:
        positive_index = torch.zeros(0, dtype=torch.int64, device=device)
        positive_box = torch.zeros(0, dtype=torch.int64, device=device)
    anchor = anchors[positive_index % n_a]
    owner_boxes = boxes[positive_box]
    reg = coder.encode_rows(owner_boxes, anchor_reference(anchor))
    return AnchorTargets(cls=cls, cls_weight=cls_weight, positive_index=positive_index, reg=reg, boxes=owner_boxes)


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
        anchors = self.anchors(output.grid, output.cls_logits.device)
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
        anchors = self.anchors(output.grid, output.cls_logits.device)
        logits, reg = self._flat(output)
        return [self.decode_frame(logits[b], reg[b], anchors) for b in range(logits.shape[0])]

    def decode_frame(self, logits: torch.Tensor, reg: torch.Tensor, anchors: torch.Tensor) -> Detections:
        """Detections of one frame from ``logits [N_a]`` and residuals ``reg [N_a, R]`` of
        ``anchors [N_a, 7]``."""
        k, a = len(self.class_table), len(ANCHOR_HEADINGS)
        values, anchor_index, _ = top_candidates(torch.sigmoid(logits), 1, self.config.decode)
        class_index = anchor_index // a % k
        anchor = anchors[anchor_index]
        boxes = self.coder.decode_rows(reg[anchor_index], anchor_reference(anchor))
        return nms_per_class(boxes, values, class_index, self.config.model.classes, self.config.decode)
