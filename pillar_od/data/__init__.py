"""Datasets, the frame containers they yield, batching and augmentation."""

from .custom import CustomDataset
from .dataset import FrameDataset, Transform
from .errors import DataError
from .frame import (
    LEVEL_1,
    LEVEL_2,
    LEVEL_UNSET,
    TYPE_CYCLIST,
    TYPE_NAMES,
    TYPE_PEDESTRIAN,
    TYPE_SIGN,
    TYPE_VEHICLE,
    Batch,
    Frame,
    collate,
)
from .kitti import KittiDataset
from .waymo import WaymoDataset

__all__ = [
    "LEVEL_1",
    "LEVEL_2",
    "LEVEL_UNSET",
    "TYPE_CYCLIST",
    "TYPE_NAMES",
    "TYPE_PEDESTRIAN",
    "TYPE_SIGN",
    "TYPE_VEHICLE",
    "Batch",
    "CustomDataset",
    "DataError",
    "Frame",
    "FrameDataset",
    "KittiDataset",
    "Transform",
    "WaymoDataset",
    "collate",
]
