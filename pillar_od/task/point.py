"""The point head (the paper's Table 3 middle row, a VoteNet-style prediction on a pillar
backbone): every LiDAR point predicts a class score and the box it lies in.

**Head.** The backbone's output map is sampled at each in-range point by bilinear
interpolation (``pillar_ext.bilinear_gather`` at the point's position in output-grid cell
units, docs/conventions.md: cell (r, c) holds its feature at (c + 0.5, r + 0.5)); with
the point's offset from its output cell's centre and its height (:data:`LOCAL_FEATURES`:
the paper does not say what else its point head sees; VoteNet's points carry their
coordinates, and a box centre regressed from the point needs to know where the point is),
a point MLP per branch (``layers`` x Linear + BN + ReLU of ``width`` channels) and a linear
layer give class logits ``[N, K]`` and box values ``[N, R]`` per point. N varies from batch to batch;
``point_batch`` says which frame each point belongs to.

**Targets.** A point strictly inside a ground-truth box of a class the model predicts (3D
test, ``pillar_ext.points_in_boxes``; the lowest-index box of its frame when boxes overlap)
is foreground of that class and regresses that box relative to its own position: the centre
offset from the point's (x, y) over the prior's diagonal (``model.head.position_scale``),
dz from the class prior's centre height, log sizes over the prior, and the heading form
(the shared :class:`~pillar_od.task.box_coder.BoxCoder`). Points neither count as positive
nor as negative (weight 0) when they lie inside a box with fewer than
``loss.min_box_points`` points, or above an ignore region of the frame (BEV test) without
being foreground.

**Loss.** Focal loss on every point, SmoothL1 on the foreground points' regression, both
divided by the number of foreground points.

**Decoding.** Per frame, the sigmoid score of every (point, class) pair, top-k, boxes
decoded against their points, NMS per class (:mod:`pillar_od.task.decode`): the many
points of one object vote for nearly the same box and NMS keeps the best.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

import pillar_ext

from ..config import ModelConfig
from ..data.frame import Batch
from ..model.layers import PointMLP
from .base import ClassTable, DetectionTask, HeadInputs, LossTerms, Targets, box_coder
from .box_coder import BoxCoder
from .decode import (
    Detections,
    PaddedDetections,
    nms_per_class,
    padded_nms_per_class,
    padded_top_candidates,
    top_candidates,
)
from .pillar import init_prediction_layers


@dataclass
class PointOutput:
    """Predictions per in-range point.

    Attributes:
        cls_logits: ``[N, K]`` logits, one column per configured class.
        box_regression: ``[N, R]`` box values relative to each point (see the box coder).
        points: ``[N, 3]`` float32 x, y, z of the points (metres).
        point_batch: ``[N]`` int64 frame of each point.
        batch_size: B.
        point_mask: ``[N]`` bool, the rows that are points in the static-shape forward
            (:class:`~pillar_od.task.base.HeadInputs`); None: all.
    """

    cls_logits: torch.Tensor
    box_regression: torch.Tensor
    points: torch.Tensor
    point_batch: torch.Tensor
    batch_size: int
    point_mask: torch.Tensor | None = None


# Besides the gathered features, each point's MLP sees where the point is: its offset from
# its output cell's centre (cell units, in [-0.5, 0.5)) and its height z (metres).
LOCAL_FEATURES = 3


class PointBranch(nn.Sequential):
    """``layers`` x (Linear, BN, ReLU) of ``width`` channels, then a linear layer."""

    def __init__(self, in_channels: int, width: int, layers: int, out_channels: int):
        modules: list[nn.Module] = [PointMLP(in_channels, width, layers)] if layers else []
        modules.append(nn.Linear(width if layers else in_channels, out_channels))
        super().__init__(*modules)

    @property
    def output(self) -> nn.Linear:
        return self[-1]  # type: ignore[return-value]  # Sequential indexing is typed Module; the last is the Linear


class PointHead(nn.Module):
    """``[B, in, H, W]`` and the points -> :class:`PointOutput` (logits and box per point)."""

    def __init__(self, model: ModelConfig, in_channels: int):
        super().__init__()
        head = model.head
        self.cls = PointBranch(in_channels + LOCAL_FEATURES, head.width, head.layers, len(model.classes))
        self.reg = PointBranch(in_channels + LOCAL_FEATURES, head.width, head.layers, box_coder(model).channels)
        init_prediction_layers(self.cls.output, self.reg.output)

    def forward(self, features: torch.Tensor, inputs: HeadInputs) -> PointOutput:
        coords = inputs.grid.cell_coordinates(inputs.points[:, :2].float())  # (column, row), cell units
        gathered = pillar_ext.bilinear_gather(features, coords, inputs.point_batch, mode="bilinear", check_index=False)
        local = torch.cat([coords - torch.floor(coords) - 0.5, inputs.points[:, 2:3].float()], dim=1)
        gathered = torch.cat([gathered, local.to(gathered.dtype)], dim=1)
        return PointOutput(
            self.cls(gathered),
            self.reg(gathered),
            inputs.points,
            inputs.point_batch,
            inputs.batch_size,
            inputs.point_mask,
        )


@dataclass
class PointTargets(Targets):
    """Targets of one batch's points.

    Attributes:
        cls: ``[N, K]`` float one-hot class of each point (all zero for background).
        cls_weight: ``[N]`` float 1 where the point counts in the classification loss, 0
            where it is ignored.
        positive_index: ``[P]`` int64 index of the foreground points.
        reg: ``[P, R]`` float regression targets (the box coder's encoding).
        boxes: ``[P, 7]`` the box each foreground point lies in.
        positive_class: ``[P]`` int64 their class index.
    """

    positive_class: torch.Tensor


def assign_point_targets(
    batch: Batch,
    points: torch.Tensor,
    point_batch: torch.Tensor,
    classes: ClassTable,
    coder: BoxCoder,
    min_box_points: int = 1,
) -> PointTargets:
    """Targets of ``batch``'s ground truth for ``points [N, 3]`` (x, y, z metres) of frames
    ``point_batch [N]``; see the module docstring for the rules."""
    device = points.device
    points = points[:, :3].float()
    boxes = batch.boxes.to(device).float()
    n = points.shape[0]
    box_class = classes.class_index(batch.labels.to(device))
    learnable = (box_class >= 0) & (batch.num_points.to(device) >= min_box_points)
    ignore_boxes = batch.ignore_boxes.to(device).float()

    # Per frame, every point is tested against the frame's boxes (the other frames' points are
    # masked out after): the slices come from the host's counts, so nothing is read back, at
    # the cost of B times the tests (cheap next to the network). Boxes of classes the model
    # does not predict get zero size, which contains nothing, so the lowest containing box
    # is the lowest of a predicted class, as the rule says.
    testable = torch.where((box_class >= 0)[:, None], boxes, boxes.new_zeros(()))
    owner = torch.full((n,), -1, dtype=torch.int64, device=device)  # index into boxes
    in_region = torch.zeros(n, dtype=torch.bool, device=device)
    box_slices, region_slices = batch.frame_slices(batch.box_counts), batch.frame_slices(batch.ignore_counts)
    for b, (box_rows, region_rows) in enumerate(zip(box_slices, region_slices)):
        mine = point_batch == b
        if box_rows.stop > box_rows.start and n:
            inside = pillar_ext.points_in_boxes(points, testable[box_rows])
            owner = torch.where(mine & (inside >= 0), inside + box_rows.start, owner)
        if region_rows.stop > region_rows.start and n:
            inside = pillar_ext.points_in_boxes(points, ignore_boxes[region_rows], bev_only=True)
            in_region |= mine & (inside >= 0)

    owned = owner >= 0
    box = owner.clamp(min=0)
    positive = owned & learnable[box] if boxes.numel() else owned
    # Weight 0: inside a box too sparse to learn, or over an ignore region without being
    # foreground.
    cls_weight = (~((owned & ~positive) | (in_region & ~positive))).float()
    positive_index = torch.nonzero(positive).squeeze(1)
    positive_box = owner[positive_index]
    positive_class = box_class[positive_box]
    cls = torch.zeros(n, len(classes), device=device)
    cls.view(-1).index_fill_(0, positive_index * len(classes) + positive_class, 1.0)
    owner_boxes = boxes[positive_box]
    reg = coder.encode(owner_boxes, points[positive_index, :2], positive_class)
    return PointTargets(cls, cls_weight, positive_index, reg, owner_boxes, positive_class)


class PointTask(DetectionTask):
    """Targets, loss and decoding of :class:`PointHead`'s output."""

    def targets(self, output: PointOutput, batch: Batch) -> PointTargets:
        return assign_point_targets(
            batch, output.points, output.point_batch, self.class_table, self.coder, self.config.loss.min_box_points
        )

    def loss(self, output: PointOutput, batch: Batch, targets: PointTargets | None = None) -> LossTerms:
        """The loss of a batch, in float32 whatever the autocast dtype of ``output``."""
        if targets is None:
            targets = self.targets(output, batch)
        logits = output.cls_logits.float()
        prediction = output.box_regression.float()[targets.positive_index]
        cls_weight = targets.cls_weight[:, None]
        return self.detection_loss(logits, cls_weight, prediction, targets)

    def predict(self, output: PointOutput) -> list[Detections]:
        detections = []
        for b in range(output.batch_size):
            mine = torch.nonzero(output.point_batch == b).squeeze(1)
            detections.append(
                self.decode_frame(output.cls_logits[mine], output.box_regression[mine], output.points[mine, :2])
            )
        return detections

    def predict_padded(self, output: PointOutput) -> PaddedDetections:
        """Per frame, the scores of every row that is not one of its points are -1 (below any
        threshold), so each frame decodes all N rows with static shapes."""
        k = output.cls_logits.shape[1]
        decode, classes = self.config.decode, self.config.model.classes
        scores = torch.sigmoid(output.cls_logits.float())
        frames = []
        for b in range(output.batch_size):
            mine = output.point_batch == b
            if output.point_mask is not None:
                mine = mine & output.point_mask
            values, point, class_index, valid = padded_top_candidates(
                torch.where(mine[:, None], scores, -1.0).reshape(-1), k, decode
            )
            boxes = self.coder.decode(output.box_regression[point], output.points[point, :2].float(), class_index)
            frames.append(padded_nms_per_class(boxes, values, class_index, valid, classes, decode))
        return PaddedDetections.stack(frames)

    def decode_frame(self, cls_logits: torch.Tensor, box_regression: torch.Tensor, xy: torch.Tensor) -> Detections:
        """Detections of one frame from its points' ``cls_logits [N, K]``, ``box_regression
        [N, R]`` and positions ``xy [N, 2]`` (metres)."""
        if cls_logits.shape[0] == 0:
            return Detections.empty(cls_logits.device)
        k = cls_logits.shape[1]
        scores = torch.sigmoid(cls_logits.float()).reshape(-1)  # index = point * K + class
        values, point, class_index = top_candidates(scores, k, self.config.decode)
        boxes = self.coder.decode(box_regression[point], xy[point].float(), class_index)
        return nms_per_class(boxes, values, class_index, self.config.model.classes, self.config.decode)
