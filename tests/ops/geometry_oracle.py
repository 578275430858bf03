"""Independent oracles and scene generators for the geometry-op tests.

The oracles use shapely's exact polygon intersection (GEOS, float64) on the float64 values
of the boxes, and plain Python loops, so that they share no code with the kernels or with
``pillar_ext.reference``.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def bev_polygons(boxes: torch.Tensor) -> np.ndarray:
    """shapely polygons of the BEV rectangles of ``boxes [K, 7]``, built in float64."""
    # Imported here: the scene generators below need no shapely, and the model tests that
    # use them run on machines without it (the lent GPUs).
    import shapely

    b = boxes.detach().cpu().double().numpy()
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    signs = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    lx = signs[None, :, 0] * b[:, 3:4]  # [K, 4] along the heading
    wy = signs[None, :, 1] * b[:, 4:5]  # [K, 4] across it
    x = b[:, 0:1] + lx * c[:, None] - wy * s[:, None]
    y = b[:, 1:2] + lx * s[:, None] + wy * c[:, None]
    return shapely.polygons(np.stack([x, y], axis=-1))


def exact_iou(a: torch.Tensor, b: torch.Tensor, iou_type: str, aligned: bool = False) -> np.ndarray:
    """IoU of boxes by exact polygon geometry: ``[N, M]`` (``[N]`` when aligned), float64.

    Boxes need positive sizes. "3d" is BEV intersection area times z overlap over the union
    volume.
    """
    import shapely

    an, bn = a.detach().cpu().double().numpy(), b.detach().cpu().double().numpy()
    pa, pb = bev_polygons(a), bev_polygons(b)
    if not aligned:
        n, m = len(an), len(bn)
        pa, pb = np.repeat(pa, m), np.tile(pb, n)
        an, bn = np.repeat(an, m, axis=0), np.tile(bn, (n, 1))
    inter = shapely.area(shapely.intersection(pa, pb))
    area_a, area_b = an[:, 3] * an[:, 4], bn[:, 3] * bn[:, 4]
    if iou_type == "bev":
        iou = inter / (area_a + area_b - inter)
    else:
        top = np.minimum(an[:, 2] + an[:, 5] / 2, bn[:, 2] + bn[:, 5] / 2)
        bottom = np.maximum(an[:, 2] - an[:, 5] / 2, bn[:, 2] - bn[:, 5] / 2)
        inter = inter * np.clip(top - bottom, 0, None)
        iou = inter / (area_a * an[:, 5] + area_b * bn[:, 5] - inter)
    return iou if aligned else iou.reshape(len(a), len(b))


def random_boxes(
    n: int, generator: torch.Generator, centre_range: float = 500.0, size_range: tuple[float, float] = (0.05, 30.0)
) -> torch.Tensor:
    """``[n, 7]`` float32 boxes: centres uniform in +-centre_range (z in +-5), sizes
    log-uniform in size_range, headings uniform in [-2 pi, 2 pi]."""
    lo, hi = math.log(size_range[0]), math.log(size_range[1])
    centre = (torch.rand(n, 2, generator=generator, dtype=torch.float64) * 2 - 1) * centre_range
    z = (torch.rand(n, 1, generator=generator, dtype=torch.float64) * 2 - 1) * 5
    size = torch.exp(lo + (hi - lo) * torch.rand(n, 3, generator=generator, dtype=torch.float64))
    heading = (torch.rand(n, 1, generator=generator, dtype=torch.float64) * 2 - 1) * 2 * math.pi
    return torch.cat([centre, z, size, heading], dim=1).float()


def overlapping_partners(
    a: torch.Tensor, generator: torch.Generator, size_range: tuple[float, float] = (0.05, 30.0)
) -> torch.Tensor:
    """For each box of ``a``, a box of random size and heading whose centre lies within the
    first box's reach (so that most pairs overlap, many partially)."""
    n = a.shape[0]
    lo, hi = math.log(size_range[0]), math.log(size_range[1])
    size = torch.exp(lo + (hi - lo) * torch.rand(n, 3, generator=generator, dtype=torch.float64))
    reach = a[:, 3:5].double().norm(dim=1, keepdim=True) / 2
    offset = (torch.rand(n, 2, generator=generator, dtype=torch.float64) * 2 - 1) * reach
    z = a[:, 2:3].double() + (torch.rand(n, 1, generator=generator, dtype=torch.float64) * 2 - 1) * a[:, 5:6].double()
    heading = (torch.rand(n, 1, generator=generator, dtype=torch.float64) * 2 - 1) * 2 * math.pi
    centre = a[:, :2].double() + offset
    return torch.cat([centre, z, size, heading], dim=1).float()


def clustered_detections(
    num_objects: int, per_object: int, generator: torch.Generator, extent: float = 75.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A detector-like top-k: ``num_objects`` vehicles and pedestrians in +-extent metres,
    each with ``per_object`` jittered detections. Returns (boxes [K, 7], scores [K],
    labels [K] int64 in {1, 2})."""
    g = generator
    labels = torch.randint(1, 3, (num_objects,), generator=g)
    size = torch.where((labels == 1)[:, None], torch.tensor([4.5, 2.0, 1.6]), torch.tensor([0.8, 0.8, 1.8]))
    size = size * (0.8 + 0.4 * torch.rand(num_objects, 3, generator=g))
    centre = (torch.rand(num_objects, 2, generator=g) * 2 - 1) * extent
    z = size[:, 2:3] / 2 - 1.8 + 0.2 * torch.randn(num_objects, 1, generator=g)
    heading = (torch.rand(num_objects, 1, generator=g) * 2 - 1) * math.pi
    objects = torch.cat([centre, z, size, heading], dim=1)
    k = num_objects * per_object
    boxes = objects.repeat_interleave(per_object, dim=0)
    scale = boxes[:, 3:4]
    boxes[:, 0:2] += 0.15 * scale * torch.randn(k, 2, generator=g)
    boxes[:, 2] += 0.1 * torch.randn(k, generator=g)
    boxes[:, 3:6] *= 1 + 0.1 * torch.randn(k, 3, generator=g)
    boxes[:, 6] += 0.1 * torch.randn(k, generator=g)
    boxes[:, 3:6] = boxes[:, 3:6].clamp(min=0.1)
    scores = torch.rand(num_objects, generator=g).repeat_interleave(per_object) * torch.rand(k, generator=g)
    return boxes.contiguous(), scores, labels.repeat_interleave(per_object)


def greedy_nms(
    iou: np.ndarray, scores: torch.Tensor, threshold: float, labels: torch.Tensor | None = None
) -> list[int]:
    """Brute-force greedy NMS over a precomputed IoU matrix, in plain Python."""
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    keep: list[int] = []
    for i in order:
        if all(iou[k, i] <= threshold or (labels is not None and int(labels[k]) != int(labels[i])) for k in keep):
            keep.append(i)
    return keep


def points_in_boxes_loop(points: torch.Tensor, boxes: torch.Tensor, bev_only: bool) -> tuple[list[int], list[float]]:
    """Plain loop: for each point the lowest index of a box strictly containing it (-1 if
    none), and the point's distance to the nearest boundary of any box (to tell apart
    points so close to a face that float32 rounding decides)."""
    result, margin = [], []
    pts = points.double().tolist()
    bxs = boxes.double().tolist()
    for x, y, z in (p[:3] for p in pts):
        found, closest = -1, math.inf
        for j, (bx, by, bz, l, w, h, yaw) in enumerate(bxs):
            dx, dy = x - bx, y - by
            u = dx * math.cos(yaw) + dy * math.sin(yaw)
            v = -dx * math.sin(yaw) + dy * math.cos(yaw)
            gaps = [abs(abs(u) - l / 2), abs(abs(v) - w / 2)]
            inside = abs(u) < l / 2 and abs(v) < w / 2
            if not bev_only:
                gaps.append(abs(abs(z - bz) - h / 2))
                inside = inside and abs(z - bz) < h / 2
            closest = min(closest, min(gaps))
            if inside and found < 0:
                found = j
        result.append(found)
        margin.append(closest)
    return result, margin
