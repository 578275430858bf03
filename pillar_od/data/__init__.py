"""Datasets, the frame containers they yield, batching and augmentation."""

from .dataset import FrameDataset, Transform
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
    "Frame",
    "FrameDataset",
    "Transform",
    "collate",
]
