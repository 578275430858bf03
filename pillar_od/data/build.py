"""Datasets and augmentation from the config: the one place that maps ``DataConfig`` to
objects, so training, evaluation and benchmarks build data the same way."""

from __future__ import annotations

from torch.utils.data import Dataset

from ..config import AugmentConfig, DataConfig
from .augment import Compose, PointJitter, RandomMirrorY, RandomRotation, RandomScaling, RandomTranslation
from .dataset import Transform
from .synthetic import SyntheticDataset


def build_dataset(config: DataConfig, split: str) -> Dataset:
    """The frames of ``split`` (without augmentation; see :func:`build_augmentation`)."""
    if config.dataset == "synthetic":
        return SyntheticDataset(config.synthetic, split)
    if config.dataset in ("kitti", "waymo", "custom"):
        return getattr(config, config.dataset).build(split)
    raise ValueError(f"data.dataset {config.dataset!r} has no builder")


def build_augmentation(config: AugmentConfig) -> Transform | None:
    """The training augmentation as one ``transform(frame, rng)``, or None when every
    part is switched off. Order: mirror, rotation, scaling, translation, point jitter."""
    parts = []
    if config.mirror_y_prob > 0:
        parts.append(RandomMirrorY(config.mirror_y_prob))
    if config.rotation_max > 0:
        parts.append(RandomRotation(config.rotation_max))
    if tuple(config.scale) != (1.0, 1.0):
        parts.append(RandomScaling(*config.scale))
    if any(s > 0 for s in config.translation_std):
        parts.append(RandomTranslation(tuple(config.translation_std)))
    if config.point_jitter > 0:
        parts.append(PointJitter(config.point_jitter))
    return Compose(parts) if parts else None
