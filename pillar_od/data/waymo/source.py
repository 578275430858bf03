"""The ``data.waymo`` config section: the converted Waymo frames' options and building a split."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ...configtools import field_values
from ..frame import TYPE_NAMES
from .dataset import POINT_FEATURES, WaymoDataset
from .range_image import LASER_NAMES


@dataclass(frozen=True)
class WaymoSource:
    """Converted Waymo frames (see :class:`~pillar_od.data.waymo.WaymoDataset`):
    ``root/<split folder>/<segment>/frame_NNN.npz`` with ``split_folders`` naming the folder
    of each split."""

    root: str = "data/waymo"
    split_folders: dict[str, str] = field(default_factory=lambda: {"train": "training", "val": "validation"})
    classes: tuple[int, ...] = (1, 2, 4)
    lasers: tuple[int, ...] = (1, 2, 3, 4, 5)
    returns: tuple[int, ...] = (0, 1)
    drop_no_label_zone: bool = True
    feature_transform: Literal["tanh", "none"] = "tanh"
    frame_stride: dict[str, int] = field(default_factory=dict)  # per split, e.g. {"val": 5}
    on_bad_frame: Literal["raise", "skip"] = "raise"

    # Waymo's vehicle frame has its origin on the ground; intensity and elongation come
    # through feature_transform (tanh: [0, 1)).
    point_features = POINT_FEATURES
    intensity_scale = 1.0
    origin_height = 0.0
    bin_columns = None  # its frames are .npz files, not .bin

    def validate(self):
        for name, values, allowed in (("classes", self.classes, TYPE_NAMES), ("lasers", self.lasers, LASER_NAMES)):
            if not values or any(v not in allowed for v in values):
                raise ValueError(f"{name} must be a non-empty subset of {sorted(allowed)}, got {list(values)}")
        if not self.returns or any(r not in (0, 1) for r in self.returns):
            raise ValueError(f"returns must be a non-empty subset of [0, 1], got {list(self.returns)}")
        if any(s < 1 for s in self.frame_stride.values()):
            raise ValueError(f"frame_stride values must be >= 1, got {self.frame_stride}")

    def build(self, split: str) -> WaymoDataset:
        """The frames of ``split`` (``root/split_folders[split]``, every ``frame_stride[split]``-th);
        the other fields are the :class:`WaymoDataset` arguments of their names."""
        folder = Path(self.root) / self.split_folders.get(split, split)
        options = field_values(self, exclude=("root", "split_folders", "frame_stride"))
        return WaymoDataset(folder, frame_stride=self.frame_stride.get(split, 1), **options)
