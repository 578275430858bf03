"""Per-pillar training targets (paper §3.3): which output cells are positive, and the box
each positive cell regresses.

A cell of the output grid is positive for class k when its centre lies strictly inside a
ground-truth box of class k (rotated BEV test, :func:`pillar_ext.points_in_boxes` with
``bev_only=True``); when boxes overlap, the first containing box (lowest index in its frame)
owns the cell. No anchors, no IoU matching.

Regression targets of a positive cell at centre (x_c, y_c), owned by box
(x, y, z, l, w, h, theta) of a class with size prior (l_p, w_p, h_p) and centre-height
prior z_p, with d_p = sqrt(l_p^2 + w_p^2) the prior's BEV diagonal:

    dx = (x - x_c) / d_p      dy = (y - y_c) / d_p      dz = (z - z_p) / h_p
    dl = log(l / l_p)         dw = log(w / w_p)         dh = log(h / h_p)
    heading, by ``HeadConfig.heading``:
      "direct"       theta, compared as a wrapped difference (the paper's SmoothL1(theta_p - theta_g))
      "sincos"       (sin theta, cos theta), decoded with atan2
      "axis_sincos"  (sin 2 theta, cos 2 theta, sin theta, cos theta): the box axis from the
                     double angle (the same for theta and theta + pi, so learnt even while
                     the network cannot tell front from back), the direction from the single
                     angle: of the two headings on the axis, the one closer to (cos, sin)

Cells inside boxes with fewer than ``min_box_points`` LiDAR points are ignored (neither
positive nor negative) by the classification loss: such boxes cannot be seen, and the
evaluator drops them too. Boxes of classes the model does not predict are background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

import pillar_ext

from .config import ClassConfig
from .model.views import Grid


@dataclass
class Targets:
    """Targets of one batch on the output grid ``[B, H, W]``.

    Attributes:
        cls: ``[B, H, W, K]`` float one-hot class of each cell (all zero for background).
        cls_weight: ``[B, H, W]`` float 1 where the cell counts in the classification loss,
            0 where it is ignored.
        positive_index: ``[P]`` int64 flat index ``b * H * W + r * W + c`` of positive cells.
        positive_class: ``[P]`` int64 class index (into the model's classes) of each.
        reg: ``[P, R]`` float regression targets (see the module docstring).
        boxes: ``[P, 7]`` the owning ground-truth box of each positive cell.
    """

    cls: torch.Tensor
    cls_weight: torch.Tensor
    positive_index: torch.Tensor
    positive_class: torch.Tensor
    reg: torch.Tensor
    boxes: torch.Tensor

    @property
    def num_positives(self) -> int:
        return int(self.positive_index.numel())


def prior_tensors(classes: tuple[ClassConfig, ...], device, dtype=torch.float32) -> torch.Tensor:
    """``[K, 4]`` (l_p, w_p, h_p, z_p) of the configured classes."""
    return torch.tensor([[*c.size, c.center_z] for c in classes], device=device, dtype=dtype)


def encode_boxes(boxes: torch.Tensor, centers: torch.Tensor, priors: torch.Tensor, heading: str) -> torch.Tensor:
    """Regression targets ``[P, R]`` of ``boxes [P, 7]`` relative to cell ``centers [P, 2]``
    (metres) and per-box ``priors [P, 4]`` (l_p, w_p, h_p, z_p)."""
    diagonal = torch.sqrt(priors[:, 0] ** 2 + priors[:, 1] ** 2)
    offsets = [
        (boxes[:, 0] - centers[:, 0]) / diagonal,
        (boxes[:, 1] - centers[:, 1]) / diagonal,
        (boxes[:, 2] - priors[:, 3]) / priors[:, 2],
        torch.log(boxes[:, 3] / priors[:, 0]),
        torch.log(boxes[:, 4] / priors[:, 1]),
        torch.log(boxes[:, 5] / priors[:, 2]),
    ]
    theta = boxes[:, 6]
    if heading == "sincos":
        offsets += [torch.sin(theta), torch.cos(theta)]
    elif heading == "axis_sincos":
        offsets += [torch.sin(2 * theta), torch.cos(2 * theta), torch.sin(theta), torch.cos(theta)]
    else:
        offsets.append(theta)
    return torch.stack(offsets, dim=1)


def decode_boxes(reg: torch.Tensor, centers: torch.Tensor, priors: torch.Tensor, heading: str) -> torch.Tensor:
    """Inverse of :func:`encode_boxes`: boxes ``[P, 7]`` from ``reg [P, R]``. Log sizes are
    clamped to |.| <= 4 (a factor e^4 about the prior) so an untrained network cannot
    overflow; the heading is wrapped to [-pi, pi)."""
    reg = reg.float()
    diagonal = torch.sqrt(priors[:, 0] ** 2 + priors[:, 1] ** 2)
    x = centers[:, 0] + reg[:, 0] * diagonal
    y = centers[:, 1] + reg[:, 1] * diagonal
    z = priors[:, 3] + reg[:, 2] * priors[:, 2]
    size = priors[:, :3] * torch.exp(reg[:, 3:6].clamp(-4.0, 4.0))
    if heading == "sincos":
        theta = torch.atan2(reg[:, 6], reg[:, 7])
    elif heading == "axis_sincos":
        axis = 0.5 * torch.atan2(reg[:, 6], reg[:, 7])
        forward = torch.cos(axis) * reg[:, 9] + torch.sin(axis) * reg[:, 8]  # (cos, sin) . axis direction
        theta = torch.where(forward >= 0, axis, axis + math.pi)
        theta = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi
    else:
        theta = torch.remainder(reg[:, 6] + math.pi, 2 * math.pi) - math.pi
    return torch.cat([x[:, None], y[:, None], z[:, None], size, theta[:, None]], dim=1)


def assign_targets(
    boxes: torch.Tensor,
    labels: torch.Tensor,
    num_points: torch.Tensor,
    box_batch: torch.Tensor,
    batch_size: int,
    grid: Grid,
    classes: tuple[ClassConfig, ...],
    heading: str,
    min_box_points: int = 1,
) -> Targets:
    """Targets for a batch of ground truth on the output ``grid`` (x, y metres).

    Args:
        boxes: ``[M, 7]`` ground-truth boxes of all frames; ``labels [M]`` Waymo type ids;
            ``num_points [M]`` LiDAR points in each box; ``box_batch [M]`` frame of each.
        batch_size: B; ``classes``: the model's classes (their order is the channel order).
        heading: ``"sincos"`` or ``"direct"`` (the regression layout).
        min_box_points: boxes with fewer points are ignored, not learnt.
    """
    device = boxes.device
    h, w = grid.shape
    hw = h * w
    k = len(classes)
    centers = grid.cell_centers(device=device)  # [HW, 2]
    centers3 = torch.cat([centers, torch.zeros_like(centers[:, :1])], dim=1)
    class_of_type = torch.full((max(c.type_id for c in classes) + 1,), -1, dtype=torch.int64, device=device)
    for i, c in enumerate(classes):
        class_of_type[c.type_id] = i
    labels = labels.to(device)
    known = labels < class_of_type.numel()
    box_class = torch.where(known, class_of_type[labels.clamp(0, class_of_type.numel() - 1)], -1)
    learnable = (box_class >= 0) & (num_points.to(device) >= min_box_points)
    ignored = (box_class >= 0) & ~learnable

    cls = torch.zeros(batch_size, hw, k, device=device)
    cls_weight = torch.ones(batch_size, hw, device=device)
    positive_index, positive_box = [], []
    for b in range(batch_size):
        in_frame = torch.nonzero((box_batch.to(device) == b) & (box_class >= 0)).squeeze(1)
        if in_frame.numel() == 0:
            continue
        owner = pillar_ext.points_in_boxes(centers3, boxes[in_frame].float(), bev_only=True)  # [HW]
        owned = owner >= 0
        box = in_frame[owner.clamp(min=0)]
        is_positive = owned & learnable[box]
        cls_weight[b] = torch.where(owned & ignored[box], 0.0, 1.0)
        cells = torch.nonzero(is_positive).squeeze(1)
        cls[b, cells, box_class[box[cells]]] = 1.0
        positive_index.append(b * hw + cells)
        positive_box.append(box[cells])

    if positive_index:
        positive_index = torch.cat(positive_index)
        positive_box = torch.cat(positive_box)
    else:
        positive_index = torch.zeros(0, dtype=torch.int64, device=device)
        positive_box = torch.zeros(0, dtype=torch.int64, device=device)
    owner_boxes = boxes[positive_box].float()
    positive_class = box_class[positive_box]
    priors = prior_tensors(classes, device)[positive_class]
    reg = encode_boxes(owner_boxes, centers[positive_index % hw], priors, heading)
    return Targets(
        cls=cls.view(batch_size, h, w, k),
        cls_weight=cls_weight.view(batch_size, h, w),
        positive_index=positive_index,
        positive_class=positive_class,
        reg=reg,
        boxes=owner_boxes,
    )
