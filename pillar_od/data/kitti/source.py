"""The ``data.kitti`` config section: KITTI's options and building a split from them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from torch.utils.data import ConcatDataset, Dataset

from ...configtools import field_values
from ..class_map import check_class_map
from ..conventions import check_convention
from .dataset import DEFAULT_CLASS_MAP, KITTI_ORIGIN_HEIGHT, POINT_COLUMNS, POINT_FEATURES, KittiDataset


@dataclass(frozen=True)
class KittiSource:
    """KITTI object data (see :class:`~pillar_od.data.kitti.KittiDataset`).

    ``roots``: one KITTI folder, or several whose frames are joined (the real-data samples
    live in two). ``frames``: explicit frame ids per split, overriding ``ImageSets``.
    ``origin_height``: the LiDAR's height above the road, added to z on load (the model's
    frames have the ground at z = 0).
    """

    roots: tuple[str, ...] = ("data/kitti",)
    class_map: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_CLASS_MAP))
    crop_to_fov: bool = True
    dontcare_regions: bool = True
    points_dir: Literal["velodyne", "velodyne_reduced"] | None = None
    frames: dict[str, list[str]] = field(default_factory=dict)
    origin_height: float = KITTI_ORIGIN_HEIGHT
    on_bad_frame: Literal["raise", "skip"] = "raise"

    # The reflectance, in [0, 1] in KITTI's files (so its intensity scale is 1); velodyne/*.bin
    # rows are x, y, z, reflectance.
    point_features = POINT_FEATURES
    intensity_scale = 1.0
    bin_columns = POINT_COLUMNS

    def validate(self):
        if not self.roots:
            raise ValueError("roots must name at least one KITTI folder")
        check_class_map(self.class_map, allow_ignore=False)
        check_convention(self.point_features, self.intensity_scale, self.origin_height)

    def build(self, split: str) -> Dataset:
        """The frames of ``split`` from every root (joined when there are several); the fields
        besides ``roots`` and ``frames`` are the :class:`KittiDataset` arguments of their names."""
        kitti_split = {"train": "train", "val": "val"}.get(split, split)
        options = field_values(self, exclude=("roots", "frames"))
        datasets = [KittiDataset(root, kitti_split, frame_ids=self.frames.get(split), **options) for root in self.roots]
        return datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)
