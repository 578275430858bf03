"""Config sections for the file datasets, and building a dataset of a split from one.

Each section is a frozen dataclass (part of the run's config: YAML presets override its
fields, ``--set data.kitti.root=/data/kitti`` on the command line) with ``build(split)``:

    KittiSource(roots=("/data/kitti",)).build("val")       # -> KittiDataset
    WaymoSource(root="/data/waymo_npz").build("train")     # -> WaymoDataset of training/
    CustomSource(root="my_data", class_map={"car": 1}).build("train")

``split`` is ``"train"`` or ``"val"`` (what the training loop asks for) or any split name the
dataset knows. Validation runs when the config is loaded, so a typo fails before training.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from torch.utils.data import ConcatDataset, Dataset

from .custom import IGNORE, CustomDataset
from .frame import TYPE_NAMES
from .kitti import DEFAULT_CLASS_MAP, KittiDataset
from .waymo import WaymoDataset
from .waymo_range_image import LASER_NAMES


def _check_class_map(class_map: dict, allow_ignore: bool) -> None:
    if not class_map:
        raise ValueError("class_map must name at least one class")
    for name, value in class_map.items():
        if allow_ignore and value == IGNORE:
            continue
        if not isinstance(value, int) or isinstance(value, bool) or value not in TYPE_NAMES:
            allowed = f"a class id in {sorted(TYPE_NAMES)}" + (" or 'ignore'" if allow_ignore else "")
            raise ValueError(f"class_map[{name!r}] must be {allowed}, got {value!r}")


@dataclass(frozen=True)
class KittiSource:
    """KITTI object data (see :class:`~pillar_od.data.kitti.KittiDataset`).

    ``roots``: one KITTI folder, or several whose frames are joined (the real-data samples
    live in two). ``frames``: explicit frame ids per split, overriding ``ImageSets``.
    """

    roots: tuple[str, ...] = ("data/kitti",)
    class_map: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_CLASS_MAP))
    crop_to_fov: bool = True
    dontcare_regions: bool = True
    points_dir: Literal["velodyne", "velodyne_reduced"] | None = None
    frames: dict[str, list[str]] = field(default_factory=dict)
    on_bad_frame: Literal["raise", "skip"] = "raise"

    def validate(self):
        if not self.roots:
            raise ValueError("roots must name at least one KITTI folder")
        _check_class_map(self.class_map, allow_ignore=False)

    def build(self, split: str) -> Dataset:
        kitti_split = {"train": "train", "val": "val"}.get(split, split)
        datasets = [
            KittiDataset(
                root,
                kitti_split,
                frame_ids=self.frames.get(split),
                class_map=self.class_map,
                crop_to_fov=self.crop_to_fov,
                dontcare_regions=self.dontcare_regions,
                points_dir=self.points_dir,
                on_bad_frame=self.on_bad_frame,
            )
            for root in self.roots
        ]
        return datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)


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

    def validate(self):
        for name, values, allowed in (("classes", self.classes, TYPE_NAMES), ("lasers", self.lasers, LASER_NAMES)):
            if not values or any(v not in allowed for v in values):
                raise ValueError(f"{name} must be a non-empty subset of {sorted(allowed)}, got {list(values)}")
        if not self.returns or any(r not in (0, 1) for r in self.returns):
            raise ValueError(f"returns must be a non-empty subset of [0, 1], got {list(self.returns)}")
        if any(s < 1 for s in self.frame_stride.values()):
            raise ValueError(f"frame_stride values must be >= 1, got {self.frame_stride}")

    def build(self, split: str) -> WaymoDataset:
        folder = Path(self.root) / self.split_folders.get(split, split)
        return WaymoDataset(
            folder,
            classes=self.classes,
            lasers=self.lasers,
            returns=self.returns,
            drop_no_label_zone=self.drop_no_label_zone,
            feature_transform=self.feature_transform,
            frame_stride=self.frame_stride.get(split, 1),
            on_bad_frame=self.on_bad_frame,
        )


@dataclass(frozen=True)
class CustomSource:
    """A folder in the custom format (``docs/custom_data.md``). Splits come from
    ``splits/<split>.txt``; ``class_map`` values are class ids or ``"ignore"``."""

    root: str = "data/custom"
    class_map: dict[str, int | str] = field(default_factory=lambda: {"car": 1, "pedestrian": 2, "cyclist": 4})
    point_features: tuple[str, ...] = ("intensity",)
    bin_columns: int = 4
    unknown_classes: Literal["error", "drop", "ignore"] = "error"
    drop_nan_points: bool = False
    on_bad_frame: Literal["raise", "skip"] = "raise"

    def validate(self):
        _check_class_map(self.class_map, allow_ignore=True)
        if self.bin_columns < 3:
            raise ValueError(f"bin_columns must be >= 3, got {self.bin_columns}")

    def build(self, split: str) -> CustomDataset:
        return CustomDataset(
            self.root,
            self.class_map,
            split=split,
            point_features=self.point_features,
            bin_columns=self.bin_columns,
            unknown_classes=self.unknown_classes,
            drop_nan_points=self.drop_nan_points,
            on_bad_frame=self.on_bad_frame,
        )
