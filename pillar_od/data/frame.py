"""The typed containers every dataset yields and every model consumes.

A dataset's ``__getitem__`` returns one :class:`Frame`; :func:`collate` batches frames into a
:class:`Batch` with flat points and boxes plus a batch index, so that no padding is needed
for variable point and box counts.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch

# Waymo object type ids, used as class labels throughout.
TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_CYCLIST = 1, 2, 3, 4
TYPE_NAMES = {TYPE_VEHICLE: "VEHICLE", TYPE_PEDESTRIAN: "PEDESTRIAN", TYPE_SIGN: "SIGN", TYPE_CYCLIST: "CYCLIST"}

# Difficulty levels (0 = not set; the evaluator derives it from the point count).
LEVEL_UNSET, LEVEL_1, LEVEL_2 = 0, 1, 2


@dataclass
class Frame:
    """One LiDAR sweep with its labels, in the vehicle frame (x forward, y left, z up).

    Attributes:
        points: ``[N, 3 + F]`` float32: x, y, z in metres, then F features (intensity,
            elongation for the built-in datasets).
        boxes: ``[M, 7]`` float32 ``(x, y, z, l, w, h, heading)`` (geometric centre).
        labels: ``[M]`` int64 Waymo type ids (1 vehicle, 2 pedestrian, 3 sign, 4 cyclist).
        num_points: ``[M]`` int64 LiDAR points inside each box.
        difficulty: ``[M]`` int64, 1 = LEVEL_1, 2 = LEVEL_2, 0 = not set.
        frame_id: a name unique within the dataset.
        object_ids: ``[M]`` int64 ids stable across a sequence, or None.
        ignore_boxes: ``[K, 7]`` float32 regions whose detections are neither true nor false
            positives (KITTI DontCare, Waymo no-label zones), or None.
        meta: dataset-specific extras (calibration, timestamps, neighbour classes).
    """

    points: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    num_points: torch.Tensor
    difficulty: torch.Tensor
    frame_id: str
    object_ids: torch.Tensor | None = None
    ignore_boxes: torch.Tensor | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.points.dim() != 2 or self.points.shape[1] < 3:
            raise ValueError(f"Frame {self.frame_id}: points must be [N, 3+F], got {tuple(self.points.shape)}")
        if self.boxes.dim() != 2 or self.boxes.shape[1] != 7:
            raise ValueError(f"Frame {self.frame_id}: boxes must be [M, 7], got {tuple(self.boxes.shape)}")
        m = self.boxes.shape[0]
        for name in ("labels", "num_points", "difficulty"):
            value = getattr(self, name)
            if value.shape != (m,):
                raise ValueError(f"Frame {self.frame_id}: {name} must be [{m}], got {tuple(value.shape)}")

    @property
    def num_features(self) -> int:
        """F, the point features after x, y, z."""
        return self.points.shape[1] - 3

    def with_(self, **changes) -> Frame:
        """A copy with some fields replaced (frames are treated as immutable)."""
        return replace(self, **changes)


@dataclass
class Batch:
    """Frames batched for a model: flat points and boxes, each with the index of its frame.

    Attributes:
        points: ``[P, 3 + F]`` float32, all frames' points concatenated.
        point_batch: ``[P]`` int64 frame of each point.
        boxes: ``[K, 7]``, labels, num_points, difficulty: ``[K]``: all frames' labels.
        box_batch: ``[K]`` int64 frame of each box.
        ignore_boxes: ``[I, 7]`` float32 all frames' ignore regions (``Frame.ignore_boxes``);
            ``ignore_box_batch [I]`` int64 the frame of each.
        frame_ids: the frames' ids, in batch order.
        frames: the original frames (on the CPU), for evaluation and pictures.
        box_counts, ignore_counts: boxes and ignore regions per frame, on the host: frame b's
            rows are a slice of ``boxes`` (``ignore_boxes``), so code on a GPU can take
            them without reading ``box_batch`` back.
        targets: the detection task's targets of the batch when the DataLoader's workers
            assigned them (``train.targets_in_loader``; a
            :class:`~pillar_od.task.base.Targets`), else None.
        points_in_range: every point is one the detector's crop keeps (the workers cropped
            the batch: ``train.crop_in_loader``), so the forward need not crop.
    """

    points: torch.Tensor
    point_batch: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    num_points: torch.Tensor
    difficulty: torch.Tensor
    box_batch: torch.Tensor
    ignore_boxes: torch.Tensor
    ignore_box_batch: torch.Tensor
    frame_ids: list[str]
    frames: list[Frame] = field(default_factory=list, repr=False)
    box_counts: tuple[int, ...] = ()
    ignore_counts: tuple[int, ...] = ()
    targets: Any = None
    points_in_range: bool = False

    def frame_slices(self, counts: tuple[int, ...]) -> list[slice]:
        """Per frame, the slice of its rows in a per-frame concatenation with ``counts``."""
        if len(counts) != self.batch_size:
            raise ValueError(f"{len(counts)} per-frame counts for a batch of {self.batch_size} frames")
        ends = list(itertools.accumulate(counts))
        return [slice(end - count, end) for count, end in zip(counts, ends)]

    @property
    def batch_size(self) -> int:
        return len(self.frame_ids)

    def to(self, device, non_blocking: bool = False) -> Batch:
        """Moves the tensors and ``targets`` (not ``frames``) to ``device``."""
        moved = {
            f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
            for f in fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        if self.targets is not None:
            moved["targets"] = self.targets.to(device, non_blocking=non_blocking)
        return replace(self, **moved)

    def pin_memory(self) -> Batch:
        """Called by DataLoader(pin_memory=True)."""
        pinned = {
            f.name: getattr(self, f.name).pin_memory()
            for f in fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        if self.targets is not None:
            pinned["targets"] = self.targets.pin_memory()
        return replace(self, **pinned)


def collate(frames: list[Frame]) -> Batch:
    """Batches frames (a ``DataLoader`` ``collate_fn``). All frames must have the same number of
    point features."""
    if not frames:
        raise ValueError("collate needs at least one frame")
    widths = {f.points.shape[1] for f in frames}
    if len(widths) != 1:
        raise ValueError(f"frames have different point widths {sorted(widths)}; use one dataset config")

    def batch_of(counts):
        return torch.repeat_interleave(torch.arange(len(frames)), torch.tensor(counts, dtype=torch.int64))

    ignore = [f.ignore_boxes.float() if f.ignore_boxes is not None else torch.zeros(0, 7) for f in frames]

    return Batch(
        points=torch.cat([f.points for f in frames]),
        point_batch=batch_of([f.points.shape[0] for f in frames]),
        boxes=torch.cat([f.boxes for f in frames]),
        labels=torch.cat([f.labels for f in frames]),
        num_points=torch.cat([f.num_points for f in frames]),
        difficulty=torch.cat([f.difficulty for f in frames]),
        box_batch=batch_of([f.boxes.shape[0] for f in frames]),
        ignore_boxes=torch.cat(ignore),
        ignore_box_batch=batch_of([r.shape[0] for r in ignore]),
        frame_ids=[f.frame_id for f in frames],
        frames=list(frames),
        box_counts=tuple(f.boxes.shape[0] for f in frames),
        ignore_counts=tuple(r.shape[0] for r in ignore),
    )
