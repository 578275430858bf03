"""The pillar head (paper §3.3): every output cell predicts a class score and a box.

**Head.** Classification and box regression branches, each ``layers`` x (3x3 conv, BN,
ReLU) of ``width`` channels and a final 1x1 convolution: ``[B, C, H, W]`` features to class
logits ``[B, K, H, W]`` and regression ``[B, R, H, W]`` (R = :attr:`BoxCoder.channels`).

**Targets.** A cell is positive for class k when its centre lies strictly inside a
ground-truth box of class k (rotated BEV test, ``pillar_ext.points_in_boxes(bev_only=True)``);
when boxes overlap, the first containing box (lowest index in its frame) owns the cell. A
learnable box that contains no cell centre (a pedestrian on a coarse grid) gets the cell
holding its centre, if no other box owns it. No anchors, no IoU matching. With
``loss.center_region`` below 1 (not the paper's rule) a learnable box owns only the cells
inside its length and width scaled by that fraction; the rest of it is background. Each
positive cell regresses its box relative to the cell centre
(:class:`~pillar_od.task.box_coder.BoxCoder`).

Cells count neither as positive nor as negative in the classification loss (weight 0) when
they are inside a box with fewer than ``loss.min_box_points`` LiDAR points (such boxes
cannot be seen, and the evaluator drops them too) or inside an ignore region of the frame
(``Frame.ignore_boxes``: KITTI DontCare and neighbour classes, custom ``ignore`` classes)
without being positive. Boxes of classes the model does not predict are background.

**Loss.** Focal loss on every cell with weight 1, SmoothL1 on the regression of positive
cells; both divided by the number of positives (:func:`~pillar_od.task.losses.positive_normaliser`).

**Decoding.** Sigmoid scores of every (cell, class) pair, top-k, boxes decoded relative to
the cell centres, NMS per class (:mod:`pillar_od.task.decode`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import torch
from torch import nn

import pillar_ext

from ..config import ModelConfig
from ..data.frame import Batch
from ..model.layers import conv_bn_relu
from .base import ClassTable, DetectionTask, HeadInputs, LossTerms, Targets, box_coder
from .box_coder import BoxCoder
from .decode import (
    Detections,
    PaddedDetections,
    PaddedFrame,
    nms_per_class,
    padded_nms_per_class,
    padded_top_candidates,
    top_candidates,
)
from .losses import positive_normaliser

if TYPE_CHECKING:  # pillar_od.model imports the task package
    from ..model.views import Grid

# Initial foreground probability of the classification output (RetinaNet's prior): starts
# the focal loss near its value for an all-background map instead of at log(2) per cell.
CLS_PRIOR = 0.01


@dataclass
class PillarOutput:
    """Dense per-cell predictions on the output grid.

    Attributes:
        cls_logits: ``[B, K, H, W]`` logits, one channel per configured class.
        box_regression: ``[B, R, H, W]`` box values relative to each cell (see the box coder).
        grid: the output grid in metres (x along columns, y along rows).
    """

    cls_logits: torch.Tensor
    box_regression: torch.Tensor
    grid: Grid
    z_top: torch.Tensor | None = None  # [B, H * W] highest return over each cell, -inf for none
    iou_logits: torch.Tensor | None = None  # [B, 1, H, W] predicted 3D IoU of each cell's box (logit)


def _cell_extreme(
    points: torch.Tensor,
    point_batch: torch.Tensor,
    batch_size: int,
    grid: Grid,
    reduce: str,
    point_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[B, H * W]`` float32 the largest (``reduce="amax"``) or smallest (``"amin"``) z
    (metres) of the points over each cell of ``grid``; -inf / +inf where a cell has none.
    ``point_mask [N]`` bool: only these rows are points (None: all)."""
    h, w = grid.shape
    cell, inside = _cell_of(points[:, :2].float(), grid)
    if point_mask is not None:
        inside = inside & point_mask
    # Points off the grid go to a spare last slot (no boolean mask: no host read-back).
    spare = batch_size * h * w
    flat = torch.where(inside, point_batch * (h * w) + cell, spare)
    empty = -math.inf if reduce == "amax" else math.inf
    out = points.new_full((spare + 1,), empty, dtype=torch.float32)
    out.scatter_reduce_(0, flat, points[:, 2].float(), reduce=reduce, include_self=True)
    return out[:spare].view(batch_size, h * w)


def highest_returns(
    points: torch.Tensor,
    point_batch: torch.Tensor,
    batch_size: int,
    grid: Grid,
    point_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[B, H * W]`` float32 the highest z (metres) of the points over each cell of ``grid``
    (x along columns, y along rows), -inf where a cell has none; ``point_mask [N]`` bool:
    only these rows are points (None: all)."""
    return _cell_extreme(points, point_batch, batch_size, grid, "amax", point_mask)


def _window_cells(metres: float, grid: Grid) -> int:
    """The odd number of cells closest to ``metres`` along the grid's coarser axis (>= 1)."""
    cells = max(1, round(metres / max(grid.cell)))
    return cells if cells % 2 else cells + 1


def _window_max(values: torch.Tensor, window: int) -> torch.Tensor:
    """``[B, H, W]`` the maximum over a ``window`` x ``window`` neighbourhood (same size)."""
    if window == 1:
        return values
    return nn.functional.max_pool2d(values[:, None], window, stride=1, padding=window // 2)[:, 0]


# The height map's neighbourhoods (metres): the roof of a car is the highest return within
# about half its length of any cell on it (hood and boot cells are lower); the local ground
# is the lowest return within a car's length, where the road around it shows.
ROOF_WINDOW_M = 3.0
GROUND_WINDOW_M = 6.0
HEIGHT_FEATURES = 6


def height_features(
    points: torch.Tensor,
    point_batch: torch.Tensor,
    batch_size: int,
    grid: Grid,
    top: torch.Tensor | None = None,
    point_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[B, 6, H, W]`` float32 the LiDAR's height map on the output ``grid``, handed to the
    head beside the backbone's features (``HeadConfig.height_features``): per cell whether it
    has returns (1/0), its highest and lowest return, the highest return within
    :data:`ROOF_WINDOW_M` and the lowest within :data:`GROUND_WINDOW_M`, and whether that
    neighbourhood has returns (heights in metres, vehicle frame; 0 where there are none).
    ``top [B, H * W]``: :func:`highest_returns` of the same points, when already computed;
    ``point_mask [N]`` bool: only these rows are points (None: all).

    The backbone's features carry absolute height poorly (a linear probe of the CPU model's
    backbone output explains 9% of the variance of the box centre's z; docs/results.md),
    while the roof and the road around a car fix its z and height to a few centimetres.
    """
    h, w = grid.shape
    if top is None:
        top = highest_returns(points, point_batch, batch_size, grid, point_mask)
    top = top.view(batch_size, h, w)
    low = _cell_extreme(points, point_batch, batch_size, grid, "amin", point_mask).view(batch_size, h, w)
    occupied = torch.isfinite(top)
    roof = _window_max(top, _window_cells(ROOF_WINDOW_M, grid))
    ground = -_window_max(-low, _window_cells(GROUND_WINDOW_M, grid))
    near = torch.isfinite(ground)
    zero = torch.zeros_like(top)
    maps = [
        occupied.float(),
        torch.where(occupied, top, zero),
        torch.where(occupied, low, zero),
        torch.where(torch.isfinite(roof), roof, zero),
        torch.where(near, ground, zero),
        near.float(),
    ]
    return torch.stack(maps, dim=1)


class ConvBranch(nn.Sequential):
    """``layers`` x (3x3 conv, BN, ReLU) of ``width`` channels, then a 1x1 convolution."""

    def __init__(self, in_channels: int, width: int, layers: int, out_channels: int):
        modules: list[nn.Module] = [conv_bn_relu(in_channels if i == 0 else width, width) for i in range(layers)]
        modules.append(nn.Conv2d(width if layers else in_channels, out_channels, 1))
        super().__init__(*modules)

    @property
    def output(self) -> nn.Conv2d:
        return self[-1]  # type: ignore[return-value]  # Sequential indexing is typed Module; the last is the 1x1 Conv2d


def init_prediction_layers(cls: nn.Conv2d | nn.Linear, reg: nn.Conv2d | nn.Linear) -> None:
    """Initialises a head's last classification and regression layers (with biases): small
    weights, the class bias at the :data:`CLS_PRIOR` probability, zero residuals."""
    assert cls.bias is not None and reg.bias is not None, "prediction layers have biases"
    nn.init.normal_(cls.weight, std=0.01)
    nn.init.constant_(cls.bias, -math.log((1 - CLS_PRIOR) / CLS_PRIOR))
    nn.init.normal_(reg.weight, std=0.01)
    nn.init.zeros_(reg.bias)


class PillarHead(nn.Module):
    """``[B, in, H, W]`` -> :class:`PillarOutput` (class logits and box regression per cell)."""

    def __init__(self, model: ModelConfig, in_channels: int):
        super().__init__()
        head = model.head
        self.z_from_points = head.z_reference == "points_top"
        self.height_features = head.height_features
        in_channels += HEIGHT_FEATURES if head.height_features else 0
        self.box_channels = box_coder(model).channels
        self.iou_score = head.iou_score
        self.cls = ConvBranch(in_channels, head.width, head.layers, len(model.classes))
        # The IoU prediction, when on, is one more output of the regression branch.
        self.reg = ConvBranch(in_channels, head.width, head.layers, self.box_channels + int(head.iou_score))
        init_prediction_layers(self.cls.output, self.reg.output)

    def forward(self, features: torch.Tensor, inputs: HeadInputs) -> PillarOutput:
        z_top = None
        if self.z_from_points:
            z_top = highest_returns(
                inputs.points, inputs.point_batch, inputs.batch_size, inputs.grid, inputs.point_mask
            )
        if self.height_features:
            heights = height_features(
                inputs.points, inputs.point_batch, inputs.batch_size, inputs.grid, z_top, inputs.point_mask
            )
            features = torch.cat([features, heights.to(features.dtype)], dim=1)
        reg = self.reg(features)
        iou = reg[:, self.box_channels :] if self.iou_score else None
        return PillarOutput(self.cls(features), reg[:, : self.box_channels], inputs.grid, z_top, iou)


@dataclass
class CellTargets(Targets):
    """Targets of one batch on the output grid ``[B, H, W]``.

    Attributes:
        cls: ``[B, H, W, K]`` float one-hot class of each cell (all zero for background).
        cls_weight: ``[B, H, W]`` float 1 where the cell counts in the classification loss,
            0 where it is ignored.
        positive_index: ``[P]`` int64 flat index ``b * H * W + r * W + c`` of positive cells.
        reg: ``[P, R]`` float regression targets (the box coder's encoding).
        boxes: ``[P, 7]`` the owning ground-truth box of each positive cell.
        positive_class: ``[P]`` int64 class index (into the model's classes) of each.
    """

    positive_class: torch.Tensor


def _cell_of(xy: torch.Tensor, grid: Grid) -> tuple[torch.Tensor, torch.Tensor]:
    """``(flat cell index [M], inside [M])`` of the cells holding positions ``xy [M, 2]``."""
    h, w = grid.shape
    col, row = grid.cell_coordinates(xy).floor().unbind(1)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    return (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).long(), inside


# Frames of a batch are told apart in one membership test by lifting frame b's cell centres
# and boxes to z = b * FRAME_LIFT with boxes 1 m high: a box then contains cells of its own
# frame only. Multiples of 4 are exact in float32 for any batch size used in practice.
FRAME_LIFT = 4.0
# The GPU's all-frames-at-once target assignment on the CPU too (tests of that path).
ALL_FRAMES_AT_ONCE_ON_CPU = False


def lifted_points(xy: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """``[M, 3]`` points ``(x, y, frame * FRAME_LIFT)`` of ``xy [M, 2]``."""
    return torch.cat([xy, (frame.to(xy.dtype) * FRAME_LIFT)[:, None]], dim=1)


def lifted_boxes(boxes: torch.Tensor, frame: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
    """``boxes [M, 7]`` moved to their frame's lifted plane, 1 m high; those not in ``keep``
    get zero length (a box of non-positive size contains nothing)."""
    lifted = boxes.clone()
    lifted[:, 2] = frame.to(boxes.dtype) * FRAME_LIFT
    lifted[:, 5].fill_(1.0)
    if keep is not None:
        lifted[:, 3] = torch.where(keep, lifted[:, 3], torch.zeros_like(lifted[:, 3]))
    return lifted


@functools.lru_cache(maxsize=8)
def cached_cell_centers(grid: Grid, device: torch.device) -> torch.Tensor:
    """:meth:`Grid.cell_centers` (float32 ``[H * W, 2]``), made once per grid and device:
    the targets and losses of every step use the same (a few small kernels a step
    otherwise). Read only. Ordinary tensors even when first made under inference mode (an
    evaluation's loss): a training step may use them after."""
    with torch.inference_mode(False), torch.no_grad():
        return grid.cell_centers(device=device)


@functools.lru_cache(maxsize=8)
def cached_lifted_cells(grid: Grid, batch_size: int, device: torch.device) -> torch.Tensor:
    """``[B * H * W, 3]``: every frame's lifted cell centres (:func:`lifted_points`), made
    once per grid, batch size and device as :func:`cached_cell_centers`. Read only."""
    with torch.inference_mode(False), torch.no_grad():
        centers = cached_cell_centers(grid, device)
        frame_of_cell = torch.arange(batch_size, device=device).repeat_interleave(centers.shape[0])
        return lifted_points(centers.repeat(batch_size, 1), frame_of_cell)


def _owners(
    cells3: torch.Tensor,
    boxes: torch.Tensor,
    box_batch: torch.Tensor,
    candidate: torch.Tensor,
    learnable: torch.Tensor,
    grid: Grid,
) -> torch.Tensor:
    """``[B * H * W]`` int64 index (into ``boxes``) of the box owning each cell, -1 for none.

    ``cells3 [B * H * W, 3]`` are the lifted cell centres of every frame. A cell belongs to
    the lowest-index ``candidate`` box of its frame containing its centre; a ``learnable``
    box that contains no cell centre takes the cell holding its own centre when no box owns
    it (the lowest such box when several want one cell). No host synchronisation."""
    hw = grid.shape[0] * grid.shape[1]
    owner = pillar_ext.points_in_boxes(cells3, lifted_boxes(boxes, box_batch, candidate), bev_only=False)
    counts = torch.zeros(boxes.shape[0] + 1, dtype=torch.int64, device=owner.device)
    counts.index_add_(0, torch.where(owner >= 0, owner, boxes.shape[0]), torch.ones_like(owner))
    cell, inside = _cell_of(boxes[:, :2], grid)
    cell = box_batch * hw + cell
    orphan = learnable & (counts[:-1] == 0) & inside
    orphan &= owner.gather(0, torch.where(orphan, cell, 0)) < 0
    # Scatter each orphan to its cell (a spare slot at the end for the rest); lowest box wins.
    claim = torch.full((owner.shape[0] + 1,), boxes.shape[0], dtype=torch.int64, device=owner.device)
    index = torch.arange(boxes.shape[0], device=owner.device)
    claim.scatter_reduce_(0, torch.where(orphan, cell, owner.shape[0]), index, "amin")
    claim = claim[:-1]
    return torch.where(claim < boxes.shape[0], claim, owner)


def _batch_owners(
    cells3: torch.Tensor,
    boxes: torch.Tensor,
    box_batch: torch.Tensor,
    candidate: torch.Tensor,
    learnable: torch.Tensor,
    grid: Grid,
    batch_size: int,
) -> torch.Tensor:
    """:func:`_owners` of a batch. On a GPU all frames in one test: there a host
    synchronisation per frame costs more than testing every box against every frame's cells.
    On the CPU frame by frame, where selecting a frame's boxes is free and the all-frames
    test would do ``batch_size`` times the work."""
    if cells3.device.type != "cpu" or batch_size == 1 or ALL_FRAMES_AT_ONCE_ON_CPU:
        return _owners(cells3, boxes, box_batch, candidate, learnable, grid)
    hw = grid.shape[0] * grid.shape[1]
    owner = torch.full((batch_size * hw,), -1, dtype=torch.int64)
    for b in range(batch_size):
        mine = torch.nonzero(box_batch == b).squeeze(1)
        frame = slice(b * hw, (b + 1) * hw)
        # Frame 0's cells (z = 0) and the frame's boxes moved to frame 0.
        local = _owners(cells3[:hw], boxes[mine], box_batch[mine] - b, candidate[mine], learnable[mine], grid)
        owner[frame] = torch.where(local >= 0, mine[local.clamp(min=0)] if mine.numel() else local, -1)
    return owner


def assign_cell_targets(
    batch: Batch,
    grid: Grid,
    classes: ClassTable,
    coder: BoxCoder,
    min_box_points: int = 1,
    z_top: torch.Tensor | None = None,
    center_region: float = 1.0,
) -> CellTargets:
    """Targets of ``batch``'s ground truth on the output ``grid`` (x, y metres); see the
    module docstring for the rules. ``z_top [B, H * W]``: the head's highest returns, when
    its z reference is the points'. ``center_region`` in (0, 1]: learnable boxes own only
    the cells inside their length and width scaled by it about the centre (the rest of the
    box is background; ``LossConfig.center_region``); boxes not learnt keep their full
    extent, where cells are ignored.

    On a GPU all frames at once (one membership test over the batch's cells, see
    :data:`FRAME_LIFT`); the only host synchronisation is the count of positive cells."""
    device = batch.boxes.device
    boxes = batch.boxes.float()
    h, w = grid.shape
    hw = h * w
    b_count = batch.batch_size
    centers = cached_cell_centers(grid, device)  # [HW, 2]
    cells3 = cached_lifted_cells(grid, b_count, device)  # [B * HW, 3]
    box_class = classes.class_index(batch.labels.to(device))
    learnable = (box_class >= 0) & (batch.num_points.to(device) >= min_box_points)
    ignored = (box_class >= 0) & ~learnable
    box_batch = batch.box_batch.to(device)

    owning = boxes
    if center_region != 1.0:
        owning = boxes.clone()
        scale = torch.where(learnable, center_region, 1.0).to(boxes.dtype)
        owning[:, 3:5] *= scale[:, None]
    owner = _batch_owners(cells3, owning, box_batch, box_class >= 0, learnable, grid, b_count)
    owned = owner >= 0
    box = owner.clamp(min=0)
    is_positive = owned & learnable[box] if boxes.shape[0] else owned
    cls_weight = (
        torch.where(owned & ignored[box], 0.0, 1.0) if boxes.shape[0] else torch.ones(b_count * hw, device=device)
    )
    if batch.ignore_boxes.shape[0]:
        regions = batch.ignore_boxes.to(device).float()
        in_region = (
            pillar_ext.points_in_boxes(cells3, lifted_boxes(regions, batch.ignore_box_batch.to(device)), bev_only=False)
            >= 0
        )
        cls_weight = torch.where(in_region & ~is_positive, 0.0, cls_weight)

    positive_index = torch.nonzero(is_positive).squeeze(1)  # [P] flat b * HW + cell
    positive_box = box[positive_index]
    positive_class = box_class[positive_box]
    cls = torch.zeros(b_count * hw, len(classes), device=device)
    cls.view(-1).index_fill_(0, positive_index * len(classes) + positive_class, 1.0)
    owner_boxes = boxes[positive_box]
    top = None if z_top is None else z_top.reshape(-1)[positive_index]
    reg = coder.encode(owner_boxes, centers[positive_index % hw], positive_class, top)
    return CellTargets(
        cls=cls.view(b_count, h, w, len(classes)),
        cls_weight=cls_weight.view(b_count, h, w),
        positive_index=positive_index,
        positive_class=positive_class,
        reg=reg,
        boxes=owner_boxes,
    )


class PillarTask(DetectionTask):
    """Targets, loss and decoding of :class:`PillarHead`'s output."""

    def targets(self, output: PillarOutput, batch: Batch) -> CellTargets:
        return self._assign(batch, output.grid, output.z_top)

    @property
    def targets_known_before_forward(self) -> bool:
        # With the points' z reference the targets need the forward's highest returns.
        return self.config.model.head.z_reference == "prior"

    def targets_before_forward(self, batch: Batch, grid: Grid) -> CellTargets | None:
        """As :meth:`targets`, when the head's z reference is its class prior: with
        ``points_top`` the targets need the forward's highest returns."""
        return self._assign(batch, grid, None) if self.targets_known_before_forward else None

    def _assign(self, batch: Batch, grid: Grid, z_top: torch.Tensor | None) -> CellTargets:
        loss = self.config.loss
        return assign_cell_targets(
            batch, grid, self.class_table, self.coder, loss.min_box_points, z_top, loss.center_region
        )

    def loss(self, output: PillarOutput, batch: Batch, targets: CellTargets | None = None) -> LossTerms:
        """The loss of a batch, in float32 whatever the autocast dtype of ``output``."""
        if targets is None:
            targets = self.targets(output, batch)
        logits = output.cls_logits.float().permute(0, 2, 3, 1)  # [B, H, W, K] (free for channels-last)
        reg_map = output.box_regression.float().permute(0, 2, 3, 1)
        prediction = reg_map.reshape(-1, reg_map.shape[-1])[targets.positive_index]
        cls_weight = targets.cls_weight[..., None]
        terms = self.detection_loss(logits, cls_weight, prediction, targets)
        if output.iou_logits is not None:
            iou = self.iou_loss(output.iou_logits, output, prediction, targets)
            terms = replace(terms, total=terms.total + self.config.loss.iou_weight * iou, iou=iou.detach())
        return terms

    def iou_loss(
        self, iou_logits: torch.Tensor, output: PillarOutput, prediction: torch.Tensor, targets: CellTargets
    ) -> torch.Tensor:
        """The IoU branch's loss (added to the total times ``loss.iou_weight``): at each
        positive cell, the binary cross-entropy of the predicted IoU (``iou_logits [B, 1, H,
        W]``) against the 3D IoU of the cell's decoded box (no gradient through the box) with
        its ground truth, divided by the positive normaliser."""
        hw = output.grid.shape[0] * output.grid.shape[1]
        index = targets.positive_index
        centers = cached_cell_centers(output.grid, prediction.device)[index % hw]
        z_top = None if output.z_top is None else output.z_top.reshape(-1)[index]
        with torch.no_grad():
            boxes = self.coder.decode(prediction.detach(), centers, targets.positive_class, z_top)
            quality = pillar_ext.box_iou_3d(boxes, targets.boxes, aligned=True).clamp(0.0, 1.0)
        logit = iou_logits.float().permute(0, 2, 3, 1).reshape(-1)[index]
        bce = nn.functional.binary_cross_entropy_with_logits(logit, quality, reduction="sum")
        return bce / positive_normaliser(targets.num_positives, logit.device)

    def predict(self, output: PillarOutput) -> list[Detections]:
        return self._decode_frames(output, padded=False)

    def predict_padded(self, output: PillarOutput) -> PaddedDetections:
        return PaddedDetections.stack(self._decode_frames(output, padded=True))

    def _decode_frames(self, output: PillarOutput, padded: bool) -> list:
        centers = output.grid.cell_centers(device=output.cls_logits.device)
        return [
            self.decode_frame(
                output.cls_logits[b],
                output.box_regression[b],
                centers,
                None if output.z_top is None else output.z_top[b],
                None if output.iou_logits is None else output.iou_logits[b],
                padded=padded,
            )
            for b in range(output.cls_logits.shape[0])
        ]

    def decode_frame(
        self,
        cls_logits: torch.Tensor,
        box_regression: torch.Tensor,
        centers: torch.Tensor,
        z_top: torch.Tensor | None = None,
        iou_logits: torch.Tensor | None = None,
        padded: bool = False,
    ) -> Detections | PaddedFrame:
        """Detections of one frame from ``cls_logits [K, H, W]``, ``box_regression [R, H, W]``,
        the output cell ``centers [H * W, 2]`` (metres), for a points z reference the cells'
        highest returns ``z_top [H * W]``, and with the IoU branch its ``iou_logits [1, H,
        W]``: then a cell's score is ``p_class^(1 - a) * p_iou^a`` with ``a =
        decode.iou_score_weight`` (the IoU-rectified score of CIA-SSD and AFDetV2).

        Returns :class:`Detections`; with ``padded``, the fixed-shape ``(boxes, scores,
        labels, count)`` of :func:`~pillar_od.task.decode.padded_nms_per_class`."""
        k = cls_logits.shape[0]
        probabilities = torch.sigmoid(cls_logits.float())
        if iou_logits is not None:
            a = self.config.decode.iou_score_weight
            probabilities = probabilities ** (1.0 - a) * torch.sigmoid(iou_logits.float()) ** a
        scores = probabilities.permute(1, 2, 0).reshape(-1)  # index = cell * K + class
        decode, classes = self.config.decode, self.config.model.classes
        if padded:
            values, cell, class_index, valid = padded_top_candidates(scores, k, decode)
        else:
            values, cell, class_index = top_candidates(scores, k, decode)
        reg = box_regression.float().permute(1, 2, 0).reshape(-1, box_regression.shape[0])[cell]
        boxes = self.coder.decode(reg, centers[cell], class_index, None if z_top is None else z_top[cell])
        if padded:
            return padded_nms_per_class(boxes, values, class_index, valid, classes, decode)
        return nms_per_class(boxes, values, class_index, classes, decode)
