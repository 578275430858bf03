"""Points inside boxes for whole frames: ``pillar_ext.points_in_boxes`` on the points that can
be inside a box at all.

A LiDAR frame has 10^5 points and most lie far from every labelled box. Space is cut into
16 m bird's-eye tiles; each box is listed in the tiles its axis-aligned bounding square
touches, and ``points_in_boxes`` runs once per tile, on the tile's points and the tile's boxes
only (and of those, only the points inside one of the boxes' bounding squares). The result is
exactly that of calling ``points_in_boxes`` on all points: a box can only contain points of
the tiles it is listed in, and each tile's answer keeps the lowest index.
"""

from __future__ import annotations

import numpy as np
import torch

import pillar_ext

_TILE = 16.0  # metres
_PAD = 0.05  # metres of slack around each bounding square (rounding of cos / sin)


def points_in_boxes_fast(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """``[N]`` int64: the lowest index of a box strictly containing each point, -1 if none,
    as :func:`pillar_ext.points_in_boxes` (``points [N, >=3]``, ``boxes [M, 7]``)."""
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be a [N, >=3] tensor, got {getattr(points, 'shape', type(points))}")
    if not isinstance(boxes, torch.Tensor) or boxes.dim() != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes must be a [M, 7] tensor, got {getattr(boxes, 'shape', type(boxes))}")
    n, m = points.shape[0], boxes.shape[0]
    result = torch.full((n,), -1, dtype=torch.int64, device=points.device)
    if n == 0 or m == 0:
        return result
    b = boxes.detach().double().cpu().numpy()
    if not np.all(np.isfinite(b)):
        return pillar_ext.points_in_boxes(points, boxes)  # let the op report or handle it
    cos, sin = np.abs(np.cos(b[:, 6])), np.abs(np.sin(b[:, 6]))
    ex = (b[:, 3] * cos + b[:, 4] * sin) / 2 + _PAD
    ey = (b[:, 3] * sin + b[:, 4] * cos) / 2 + _PAD
    x0, y0 = float((b[:, 0] - ex).min()), float((b[:, 1] - ey).min())
    # Tiles touched by each box's bounding square.
    tx0 = np.floor((b[:, 0] - ex - x0) / _TILE).astype(np.int64)
    tx1 = np.floor((b[:, 0] + ex - x0) / _TILE).astype(np.int64)
    ty0 = np.floor((b[:, 1] - ey - y0) / _TILE).astype(np.int64)
    ty1 = np.floor((b[:, 1] + ey - y0) / _TILE).astype(np.int64)
    width = int(tx1.max()) + 1
    boxes_of_tile: dict[int, list[int]] = {}
    for k in range(m):
        for i in range(tx0[k], tx1[k] + 1):
            for j in range(ty0[k], ty1[k] + 1):
                boxes_of_tile.setdefault(int(j * width + i), []).append(k)
    xy = points[:, :2].detach().cpu().double().numpy()
    ix = np.floor((xy[:, 0] - x0) / _TILE)
    iy = np.floor((xy[:, 1] - y0) / _TILE)
    height = int(ty1.max()) + 1
    ok = (ix >= 0) & (ix < width) & (iy >= 0) & (iy < height)
    tile = np.where(ok, iy * width + ix, -1).astype(np.int64)
    has_boxes = np.zeros(width * height + 1, dtype=bool)
    has_boxes[np.fromiter(boxes_of_tile, dtype=np.int64)] = True
    candidates = np.nonzero(has_boxes[tile])[0]  # tile -1 reads the spare last entry (False)
    order = candidates[np.argsort(tile[candidates], kind="stable")]
    sorted_tiles = tile[order]
    starts = np.searchsorted(sorted_tiles, np.fromiter(boxes_of_tile, dtype=np.int64))
    ends = np.searchsorted(sorted_tiles, np.fromiter(boxes_of_tile, dtype=np.int64), side="right")
    lo_x, hi_x, lo_y, hi_y = b[:, 0] - ex, b[:, 0] + ex, b[:, 1] - ey, b[:, 1] + ey
    for ks, start, end in zip(boxes_of_tile.values(), starts, ends):
        if end == start:
            continue
        rows = order[start:end]
        # Only the tile's points inside one of its boxes' bounding squares.
        px, py = xy[rows, 0], xy[rows, 1]
        near = np.zeros(rows.shape[0], dtype=bool)
        for k in ks:
            near |= (px > lo_x[k]) & (px < hi_x[k]) & (py > lo_y[k]) & (py < hi_y[k])
        rows = rows[near]
        if rows.shape[0] == 0:
            continue
        rows_t = torch.from_numpy(rows).to(points.device)
        ks_t = torch.tensor(ks, dtype=torch.int64, device=points.device)
        inside = pillar_ext.points_in_boxes(points[rows_t], boxes[ks_t])
        hit = inside >= 0
        # A point lies in exactly one tile, so every (point, box) pair is decided once; the
        # lowest box index among the tile's boxes is the lowest overall.
        result[rows_t[hit]] = ks_t[inside[hit]]
    return result


def count_points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """``[M]`` int64: how many points each box contains (a point inside overlapping boxes
    counts for the lowest index, as ``points_in_boxes`` assigns it)."""
    owner = points_in_boxes_fast(points, boxes)
    counts = torch.zeros(boxes.shape[0], dtype=torch.int64, device=points.device)
    hit = owner >= 0
    counts.index_add_(0, owner[hit], torch.ones_like(owner[hit]))
    return counts
