"""The Waymo Open Dataset, read from the frame files of ``tools/convert_waymo.py`` (numpy only).

Layout: ``root/<segment>/frame_NNN.npz`` (one folder per segment; ``root`` is usually a split
folder such as ``waymo/training``). Each frame becomes a :class:`~pillar_od.data.frame.Frame`:

- ``points [N, 5]``: x, y, z (vehicle frame), intensity, elongation, from the lasers and
  returns asked for; intensity and elongation go through ``tanh`` by default (Waymo's raw
  intensity has a long tail; ``feature_transform="none"`` keeps the recorded values).
  Points in no-label zones are dropped unless ``drop_no_label_zone=False``.
- ``boxes`` / ``labels``: the labels of the ``classes`` asked for (Waymo type ids).
- ``num_points``: the label's ``num_lidar_points_in_box`` (the official count, which the
  evaluator uses to drop empty boxes and to set difficulty), ``difficulty``: the label's
  level, or LEVEL_2 / LEVEL_1 from the count when unset.
- ``object_ids``: a stable 63-bit hash of each label's id string (``meta["waymo"]`` keeps
  the strings), ``meta["waymo"]``: segment, timestamp, pose.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import DataError
from ..file_dataset import FileFrameDataset, Transform
from ..frame import TYPE_CYCLIST, TYPE_NAMES, TYPE_PEDESTRIAN, TYPE_VEHICLE, Frame
from ..label_points import difficulty_from_points
from .format import WaymoFrameRecord, read_record
from .range_image import LASER_NAMES

FEATURE_TRANSFORMS = ("tanh", "none")
POINT_FEATURES = ("intensity", "elongation")  # after x, y, z; the vehicle frame's origin is on the ground


@dataclass(frozen=True)
class WaymoFrameInfo:
    """``Frame.meta["waymo"]``: where the frame comes from.

    Attributes:
        segment: the segment's context name.
        frame_index: the frame's position in its segment.
        timestamp_micros: its timestamp.
        pose: ``[4, 4]`` vehicle -> world.
        object_ids: ``[M]`` the label id strings of ``Frame.boxes``.
    """

    segment: str
    frame_index: int
    timestamp_micros: int
    pose: np.ndarray
    object_ids: tuple[str, ...]


class WaymoDataset(FileFrameDataset):
    """Converted Waymo frames (see the module docstring).

    Args:
        root: a folder of segment folders written by ``tools/convert_waymo.py``.
        classes: Waymo type ids to keep as boxes (default vehicle, pedestrian, cyclist).
        lasers: laser ids to keep (1 TOP ... 5 REAR; default all).
        returns: 0 first, 1 second return (default both).
        drop_no_label_zone: drop points in no-label zones (default True).
        feature_transform: ``"tanh"`` (default) or ``"none"`` for intensity and elongation.
        segments: only these segment folder names.
        frame_stride: keep every k-th frame of each segment (the paper's code used all frames).
        on_bad_frame: ``"raise"`` or ``"skip"`` (see :mod:`pillar_od.data.file_dataset`).
        transform: ``transform(frame, rng)`` applied to each frame (augmentation), or None.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        classes: Sequence[int] = (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST),
        lasers: Sequence[int] | None = None,
        returns: Sequence[int] = (0, 1),
        drop_no_label_zone: bool = True,
        feature_transform: str = "tanh",
        segments: Sequence[str] | None = None,
        frame_stride: int = 1,
        on_bad_frame: str = "raise",
        transform: Transform | None = None,
    ):
        self.root = Path(root).expanduser()  # "~/data": the shell leaves a tilde after "=" alone
        if not self.root.is_dir():
            raise ValueError(f"Waymo root {self.root} is not a folder")
        self.classes = tuple(int(c) for c in classes)
        unknown = [c for c in self.classes if c not in TYPE_NAMES]
        if unknown:
            raise ValueError(f"classes must be Waymo type ids {sorted(TYPE_NAMES)}, got {unknown}")
        self.lasers = tuple(LASER_NAMES) if lasers is None else tuple(int(v) for v in lasers)
        if not self.lasers or any(v not in LASER_NAMES for v in self.lasers):
            raise ValueError(f"lasers must be a non-empty subset of {sorted(LASER_NAMES)}, got {lasers}")
        self.returns = tuple(int(r) for r in returns)
        if not self.returns or any(r not in (0, 1) for r in self.returns):
            raise ValueError(f"returns must be a non-empty subset of (0, 1), got {returns}")
        if feature_transform not in FEATURE_TRANSFORMS:
            raise ValueError(f"feature_transform must be one of {FEATURE_TRANSFORMS}, got {feature_transform!r}")
        if frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
        self.drop_no_label_zone = drop_no_label_zone
        self.feature_transform = feature_transform
        folders = sorted(p for p in self.root.iterdir() if p.is_dir())
        if segments is not None:
            wanted = set(segments)
            missing = wanted - {p.name for p in folders}
            if missing:
                raise ValueError(f"segments not found under {self.root}: {sorted(missing)}")
            folders = [p for p in folders if p.name in wanted]
        frame_ids = [
            f"{folder.name}/{path.name}"
            for folder in folders
            for path in sorted(folder.glob("frame_*.npz"))[::frame_stride]
        ]
        if not frame_ids:
            raise ValueError(
                f"no converted frames (<segment>/frame_NNN.npz) under {self.root}; run tools/convert_waymo.py"
            )
        super().__init__(frame_ids, name=f"Waymo {self.root}", on_bad_frame=on_bad_frame, transform=transform)

    def path(self, frame_id: str) -> Path:
        """The file of a dataset frame id (``<segment folder>/frame_NNN.npz``)."""
        return self.root / frame_id

    def _load(self, frame_id: str) -> Frame:
        path = self.path(frame_id)
        record = read_record(path)
        return frame_from_record(record, self, path)


def frame_from_record(record: WaymoFrameRecord, options: WaymoDataset, path: Path | None = None) -> Frame:
    """The :class:`Frame` of a converted record under a dataset's options."""
    keep = np.isin(record.laser, options.lasers) & np.isin(record.return_index, options.returns)
    if options.drop_no_label_zone:
        keep &= ~record.no_label_zone
    features = np.stack([record.intensity[keep], record.elongation[keep]], axis=1)
    if options.feature_transform == "tanh":
        features = np.tanh(features)
    points = np.concatenate([record.points[keep], features], axis=1).astype(np.float32)
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise DataError(path or record.frame_id, f"point {bad} is NaN or infinite; convert the segment again")
    boxes_kept = np.isin(record.types, options.classes)
    boxes = record.boxes[boxes_kept]
    if not np.isfinite(boxes).all():
        raise DataError(path or record.frame_id, "a label box is NaN or infinite")
    num_points = record.num_lidar_points_in_box[boxes_kept].astype(np.int64)
    ids = tuple(str(i) for i in record.object_ids[boxes_kept])
    return Frame(
        points=torch.from_numpy(points),
        boxes=torch.from_numpy(np.ascontiguousarray(boxes, dtype=np.float32)),
        labels=torch.from_numpy(record.types[boxes_kept].astype(np.int64)),
        num_points=torch.from_numpy(num_points),
        difficulty=torch.from_numpy(difficulty_from_points(num_points, record.difficulty[boxes_kept])),
        frame_id=record.frame_id,
        object_ids=torch.tensor([stable_id(i) for i in ids], dtype=torch.int64),
        meta={
            "waymo": WaymoFrameInfo(record.segment, record.frame_index, record.timestamp_micros, record.pose, ids),
            "source": str(path) if path else None,
        },
    )


def stable_id(text: str) -> int:
    """A non-negative int64 from an id string, the same on every machine and run."""
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little") >> 1
