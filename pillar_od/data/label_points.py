"""Per-box LiDAR point counts and the difficulty levels derived from them."""

from __future__ import annotations

import numpy as np
import torch

import pillar_ext

from .box_points import points_in_boxes_fast
from .frame import LEVEL_1, LEVEL_2, LEVEL_UNSET

# Waymo's rule, used for every dataset: a box with at most this many points is LEVEL_2.
LEVEL_2_MAX_POINTS = 5


def count_points_in_boxes(points: np.ndarray | torch.Tensor, boxes: np.ndarray | torch.Tensor) -> np.ndarray:
    """``[M]`` int64: the points strictly inside each box (``pillar_ext.points_in_boxes``).

    Args:
        points: ``[N, >= 3]`` x, y, z first, metres.
        boxes: ``[M, 7]`` ``(x, y, z, l, w, h, heading)`` in the points' frame.

    ``points_in_boxes`` gives each point to the *first* box containing it; where boxes overlap
    (a rider inside a bicycle's box, say), the later box is recounted on its own, so every box
    gets its full count. (``points_in_boxes_fast`` tests each box only on the points near it,
    with the same result as ``pillar_ext.points_in_boxes`` on all of them.)
    """
    pts = torch.as_tensor(np.asarray(points)[:, :3] if isinstance(points, np.ndarray) else points[:, :3])
    bxs = torch.as_tensor(np.asarray(boxes) if isinstance(boxes, np.ndarray) else boxes)
    pts, bxs = pts.float(), bxs.float().reshape(-1, 7)
    m = bxs.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    owner = points_in_boxes_fast(pts, bxs)
    counts = torch.bincount(owner[owner >= 0], minlength=m)
    if m > 1:
        overlap = pillar_ext.box_iou_3d(bxs, bxs) > 0
        overlap.fill_diagonal_(False)
        shadowed = overlap.tril().any(dim=1)  # overlaps an earlier box, which took the shared points
        for i in torch.nonzero(shadowed).flatten().tolist():
            counts[i] = int((points_in_boxes_fast(pts, bxs[i : i + 1]) == 0).sum())
    return counts.numpy().astype(np.int64)


def difficulty_from_points(num_points: np.ndarray, labelled: np.ndarray | None = None) -> np.ndarray:
    """``[M]`` int64 difficulty: a labelled level where set, else LEVEL_2 for boxes with at most
    5 points and LEVEL_1 otherwise (Waymo's definition; DESIGN.md section 2)."""
    num_points = np.asarray(num_points, dtype=np.int64)
    derived = np.where(num_points <= LEVEL_2_MAX_POINTS, LEVEL_2, LEVEL_1).astype(np.int64)
    if labelled is None:
        return derived
    labelled = np.asarray(labelled, dtype=np.int64)
    return np.where(labelled == LEVEL_UNSET, derived, labelled)
