"""Hand-made LiDAR-like frames for the model tests: boxes with points on their visible
surfaces, a ground plane and some clutter. Deterministic for a given seed."""

from __future__ import annotations

import math

import torch

from pillar_od.data.frame import LEVEL_1, TYPE_PEDESTRIAN, TYPE_VEHICLE, Batch, Frame, collate


def box_surface_points(box: torch.Tensor, count: int, generator: torch.Generator) -> torch.Tensor:
    """``[count, 3]`` points on the sides and top of ``box`` (x, y, z, l, w, h, heading)."""
    x, y, z, l, w, h, heading = box.tolist()
    u = torch.rand(count, 3, generator=generator) - 0.5  # box frame, in [-0.5, 0.5)
    face = torch.randint(0, 5, (count,), generator=generator)
    axis = torch.where(face < 2, 0, torch.where(face < 4, 1, 2))
    sign = torch.where(face % 2 == 0, 0.49, -0.49)
    sign = torch.where(face == 4, 0.49, sign)  # top face only (no bottom)
    u[torch.arange(count), axis] = sign
    local = u * torch.tensor([l, w, h])
    c, s = math.cos(heading), math.sin(heading)
    px = x + local[:, 0] * c - local[:, 1] * s
    py = y + local[:, 0] * s + local[:, 1] * c
    pz = z + local[:, 2]
    return torch.stack([px, py, pz], dim=1)


def make_frame(
    seed: int = 0,
    num_vehicles: int = 4,
    num_pedestrians: int = 0,
    extent: float = 14.0,
    ground_z: float = -1.0,
    points_per_box: int = 300,
    ground_points: int = 3000,
    frame_id: str | None = None,
) -> Frame:
    """A frame with non-overlapping vehicles (and pedestrians) on a grid of slots inside
    [-extent, extent]^2, points on their surfaces, a ground plane, 2 features per point."""
    g = torch.Generator().manual_seed(seed)
    boxes, labels = [], []
    slots = [(sx, sy) for sx in (-0.6, 0.0, 0.6) for sy in (-0.6, 0.0, 0.6)]
    order = torch.randperm(len(slots), generator=g).tolist()
    kinds = [TYPE_VEHICLE] * num_vehicles + [TYPE_PEDESTRIAN] * num_pedestrians
    for kind, slot in zip(kinds, order):
        sx, sy = slots[slot]
        jitter = (torch.rand(2, generator=g) - 0.5) * 0.1 * extent
        cx, cy = sx * extent + float(jitter[0]), sy * extent + float(jitter[1])
        heading = float(torch.rand(1, generator=g) * 2 * math.pi - math.pi)
        if kind == TYPE_VEHICLE:
            l, w, h = 4.0 + float(torch.rand(1, generator=g)), 1.8 + 0.3 * float(torch.rand(1, generator=g)), 1.5
        else:
            l, w, h = 0.7, 0.7, 1.8
        boxes.append([cx, cy, ground_z + h / 2, l, w, h, heading])
        labels.append(kind)
    boxes_t = torch.tensor(boxes, dtype=torch.float32).reshape(-1, 7)
    parts = [box_surface_points(b, points_per_box, g) for b in boxes_t]
    ground = torch.rand(ground_points, 3, generator=g) * torch.tensor([2 * extent, 2 * extent, 0.0])
    ground = ground - torch.tensor([extent, extent, -ground_z])
    parts.append(ground)
    xyz = torch.cat(parts)
    features = torch.rand(xyz.shape[0], 2, generator=g)
    points = torch.cat([xyz, features], dim=1)
    m = boxes_t.shape[0]
    return Frame(
        points=points,
        boxes=boxes_t,
        labels=torch.tensor(labels, dtype=torch.int64),
        num_points=torch.full((m,), points_per_box, dtype=torch.int64),
        difficulty=torch.full((m,), LEVEL_1, dtype=torch.int64),
        frame_id=frame_id or f"scene_{seed}",
    )


def batch_for(model_config, frames: list[Frame]) -> Batch:
    """``frames`` (2 features a point) collated for a model reading ``point_features`` of
    them: KITTI presets read one (reflectance), so the second is dropped."""
    batch = collate(frames)
    batch.points = batch.points[:, : 3 + model_config.point_features].contiguous()
    return batch
