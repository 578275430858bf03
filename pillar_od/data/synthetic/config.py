"""Configuration of the synthetic LiDAR dataset: the sensor, the scene generator, the splits.

Three frozen dataclasses, validated and (de)serialised like every config section
(:mod:`pillar_od.configtools`: ``validate()``, ``apply_overrides``, ``to_dict``), with errors
that name the key path; a mapping with a ``preset`` key (or, for ``sensor`` and ``scene``, a
bare preset name) starts from that preset:

- :class:`SensorConfig`: a spinning LiDAR (beams, azimuth steps, range, mounting height, noise,
  dropout), with presets ``waymo`` (Waymo top LiDAR-like), ``kitti`` (Velodyne HDL-64E-like)
  and ``tiny`` (the fast CPU default).
- :class:`SceneConfig`: the procedural street generator (extent, traffic, pedestrians,
  distractors, ground shape), with presets ``urban`` and ``tiny``.
- :class:`SyntheticConfig`: sensor + scene + split sizes + seed + cache directory; the object
  that a detector's config embeds. ``SyntheticConfig()`` is the ``tiny`` preset.

Every field that changes a generated frame enters :meth:`SyntheticConfig.cache_key`.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from functools import partial
from typing import Any

from torch.utils.data import Dataset

# Bump when the generator's output changes for the same configuration (invalidates caches).
GENERATOR_VERSION = 1

SPLITS = ("train", "val")


def _check(condition: bool, name: str, expected: str, value) -> None:
    if not condition:
        raise ValueError(f"{name} must be {expected}, got {value!r}")


def _check_range(name: str, value, low: float, high: float, *, integer: bool = False):
    kind = int if integer else (int, float)
    ok = isinstance(value, kind) and not isinstance(value, bool) and low <= value <= high
    if ok and not integer:
        ok = math.isfinite(value)
    what = "an integer" if integer else "a number"
    _check(ok, name, f"{what} in [{low}, {high}]", value)


def _check_interval(name: str, value, low: float, high: float, *, integer: bool = False):
    """A ``(min, max)`` pair inside [low, high] with min <= max."""
    kind = int if integer else (int, float)
    ok = (
        isinstance(value, tuple)
        and len(value) == 2
        and all(isinstance(v, kind) and not isinstance(v, bool) and low <= v <= high for v in value)
        and value[0] <= value[1]
    )
    _check(ok, name, f"a (min, max) tuple with {low} <= min <= max <= {high}", value)


def _check_name(name: str, value) -> None:
    _check(isinstance(value, str) and bool(value), name, "a non-empty string", value)


def _check_weights(name: str, value) -> None:
    ok = (
        isinstance(value, tuple)
        and len(value) == 4
        and all(isinstance(v, (int, float)) and v >= 0 for v in value)
        and sum(value) > 0
    )
    _check(ok, name, "4 non-negative weights (car, van, truck, bus), not all 0", value)


# Fields that state their own check (in the field's metadata, run by _check_fields), so that a
# field's bounds stand next to its default.


def _checked(default, check: Callable[[str, Any], None]) -> Any:
    return field(default=default, metadata={"check": check})


def _name(default: str) -> str:
    """A non-empty string."""
    return _checked(default, _check_name)


def _number(default: float, low: float, high: float) -> float:
    """A finite number in [low, high]."""
    return _checked(default, partial(_check_range, low=low, high=high))


def _integer(default: int, low: int, high: int) -> int:
    """An integer in [low, high]."""
    return _checked(default, partial(_check_range, low=low, high=high, integer=True))


def _interval(default: tuple, low: float, high: float, *, integer: bool = False) -> Any:
    """A ``(min, max)`` tuple with low <= min <= max <= high."""
    return _checked(default, partial(_check_interval, low=low, high=high, integer=integer))


def _per_100m(default: float) -> float:
    """A density per 100 m (of lane, kerb or pavement): a number in [0, 50]."""
    return _number(default, 0.0, 50.0)


def _probability(default: float) -> float:
    """A number in [0, 1]."""
    return _number(default, 0.0, 1.0)


def _check_fields(config) -> None:
    """Runs the check that each field of the dataclass ``config`` states, in field order."""
    for f in fields(config):
        check = f.metadata.get("check")
        if check is not None:
            check(f.name, getattr(config, f.name))


@dataclass(frozen=True)
class SensorConfig:
    """A spinning LiDAR at ``(0, 0, mount_height)`` in the vehicle frame (ground below it at z = 0).

    Beams are spread uniformly in elevation between ``elevation_min_deg`` and
    ``elevation_max_deg``; each beam fires ``azimuth_steps`` times per turn, uniformly over
    [-pi, pi). A ray returns its nearest hit within [min_range, max_range] metres, moved along
    the ray by Gaussian range noise (``range_noise_std`` metres, clipped at
    ``range_noise_clip`` standard deviations), unless it drops out: at random with probability
    ``dropout``, or because the return is too weak. The signal of a hit is
    ``reflectivity * cos(incidence) * (reference_range / range)^2``; below
    ``detection_threshold`` the return probability falls linearly to zero, so dark, grazing or
    far surfaces return fewer points, as on a real sensor.
    """

    name: str = _name("waymo")
    num_beams: int = _integer(64, 1, 512)
    elevation_max_deg: float = _number(2.4, -89.0, 89.0)
    elevation_min_deg: float = _number(-17.6, -89.0, 89.0)
    azimuth_steps: int = _integer(2650, 8, 20000)
    max_range: float = _number(75.0, 1.0, 500.0)
    min_range: float = 1.0  # in [0, max_range]: checked by validate()
    mount_height: float = _number(2.0, 0.3, 10.0)
    range_noise_std: float = _number(0.02, 0.0, 1.0)
    range_noise_clip: float = _number(3.0, 0.0, 10.0)
    dropout: float = _number(0.02, 0.0, 0.99)
    detection_threshold: float = _number(0.004, 0.0, 1.0)
    reference_range: float = _number(50.0, 1.0, 1000.0)

    def validate(self):
        _check_fields(self)
        _check(
            self.elevation_min_deg < self.elevation_max_deg,
            "elevation_min_deg",
            f"below elevation_max_deg ({self.elevation_max_deg})",
            self.elevation_min_deg,
        )
        _check_range("min_range", self.min_range, 0.0, self.max_range)

    @property
    def num_rays(self) -> int:
        return self.num_beams * self.azimuth_steps

    @classmethod
    def preset(cls, name: str) -> SensorConfig:
        """A named sensor preset: ``"waymo"``, ``"kitti"`` or ``"tiny"``."""
        return _preset(SENSOR_PRESETS, "sensor", name)

    @classmethod
    def waymo(cls) -> SensorConfig:
        """Waymo top LiDAR-like: 64 beams over +2.4..-17.6 deg, 2,650 steps, 75 m, 2 m high."""
        return cls()

    @classmethod
    def kitti(cls) -> SensorConfig:
        """Velodyne HDL-64E-like (KITTI): 64 beams over +2..-24.8 deg, 0.08 deg steps, 120 m,
        1.73 m high."""
        return cls(
            name="kitti",
            elevation_max_deg=2.0,
            elevation_min_deg=-24.8,
            azimuth_steps=4500,
            max_range=120.0,
            mount_height=1.73,
            dropout=0.03,
            detection_threshold=0.006,
        )

    @classmethod
    def tiny(cls) -> SensorConfig:
        """The CPU default: 32 beams over +2..-16 deg, 896 steps, 32 m (about 20k points)."""
        return cls(
            name="tiny",
            num_beams=32,
            elevation_max_deg=2.0,
            elevation_min_deg=-16.0,
            azimuth_steps=896,
            max_range=32.0,
        )


@dataclass(frozen=True)
class SceneConfig:
    """The procedural street-scene generator.

    Scenes fill the square |x|, |y| <= ``half_extent`` metres around the sensor (labelled
    objects stay within ``half_extent`` of it): a main road
    that the ego vehicle drives along, up to ``max_cross_roads`` crossing roads, vehicles in
    lanes and parked, pedestrians and cyclists on pavements and crossings, and distractors
    (buildings, walls, poles, trees, bushes, street furniture). Ranges written ``(min, max)``
    are sampled per frame (or per road), uniformly unless stated otherwise.

    Densities are per 100 m of lane (``traffic_per_100m``), of kerb (``parked_per_100m``) and
    of pavement (``pedestrians_per_100m``); a per-frame ``busyness`` drawn from ``busyness``
    multiplies them all, so object counts vary from quiet to crowded streets.
    """

    name: str = _name("urban")
    half_extent: float = _number(80.0, 10.0, 300.0)
    busyness: tuple[float, float] = _interval((0.3, 1.4), 0.0, 10.0)
    lanes_per_direction: tuple[int, int] = _interval((1, 3), 1, 4, integer=True)
    lane_width: tuple[float, float] = _interval((3.1, 3.7), 2.8, 4.5)
    max_cross_roads: int = _integer(2, 0, 3)
    traffic_per_100m: float = _per_100m(2.6)
    parked_per_100m: float = _per_100m(6.0)
    parking_lot_probability: float = _probability(0.25)
    pedestrians_per_100m: float = _per_100m(3.0)
    cyclists_per_100m: float = _per_100m(0.3)
    vehicle_mix: tuple[float, float, float, float] = _checked((0.72, 0.14, 0.08, 0.06), _check_weights)
    building_probability: float = _probability(0.7)
    trees_per_100m: float = _per_100m(5.0)
    poles_per_100m: float = _per_100m(3.0)
    clutter_per_100m: float = _per_100m(3.0)
    ground_slope_max: float = _number(0.03, 0.0, 0.08)
    ground_bumps: int = _integer(4, 0, 8)
    ground_bump_height: float = _number(0.8, 0.0, 3.0)

    def validate(self):
        _check_fields(self)

    @classmethod
    def preset(cls, name: str) -> SceneConfig:
        """A named scene preset: ``"urban"`` or ``"tiny"``."""
        return _preset(SCENE_PRESETS, "scene", name)

    @classmethod
    def urban(cls) -> SceneConfig:
        """Full-size streets for the Waymo-like and KITTI-like sensors (about 5-60 vehicles and
        0-40 pedestrians a frame)."""
        return cls()

    @classmethod
    def tiny(cls) -> SceneConfig:
        """Compact streets for the ``tiny`` sensor: objects within 34 m, dense traffic (about
        8-25 vehicles with points), mostly cars, a few pedestrians and cyclists, fewer
        distractors."""
        return cls(
            name="tiny",
            half_extent=34.0,
            busyness=(0.7, 1.4),
            lanes_per_direction=(1, 2),
            max_cross_roads=1,
            traffic_per_100m=4.5,
            parked_per_100m=8.0,
            parking_lot_probability=0.3,
            pedestrians_per_100m=3.0,
            cyclists_per_100m=0.6,
            vehicle_mix=(0.82, 0.12, 0.04, 0.02),
            building_probability=0.6,
            trees_per_100m=3.0,
            poles_per_100m=2.0,
            clutter_per_100m=2.0,
        )


SENSOR_PRESETS = {"waymo": SensorConfig.waymo, "kitti": SensorConfig.kitti, "tiny": SensorConfig.tiny}
SCENE_PRESETS = {"urban": SceneConfig.urban, "tiny": SceneConfig.tiny}
# A dataset preset names a sensor preset and a scene preset.
DATASET_PRESETS = {"waymo": ("waymo", "urban"), "kitti": ("kitti", "urban"), "tiny": ("tiny", "tiny")}


@dataclass(frozen=True)
class SyntheticConfig:
    """The synthetic dataset: sensor, scenes, split sizes, seed and optional disk cache.

    Frame ``i`` of split ``s`` depends only on (``sensor``, ``scene``, ``seed``, ``s``, ``i``);
    ``train_frames`` / ``val_frames`` only say how many frames each split has, and the val
    split draws from another random stream, so it never repeats a train frame.
    ``cache_dir`` (None: no cache) stores generated frames keyed by :meth:`cache_key`.
    """

    sensor: SensorConfig = field(default_factory=SensorConfig.tiny)
    scene: SceneConfig = field(default_factory=SceneConfig.tiny)
    train_frames: int = _integer(2000, 0, 10**9)
    val_frames: int = _integer(200, 0, 10**9)
    seed: int = _integer(0, 0, 2**63 - 1)
    cache_dir: str | None = None

    def validate(self):
        _check(isinstance(self.sensor, SensorConfig), "sensor", "a SensorConfig", self.sensor)
        _check(isinstance(self.scene, SceneConfig), "scene", "a SceneConfig", self.scene)
        # The sections are validated where they are built from YAML; here too, for a config
        # built in code (SyntheticDataset validates the config it is given).
        for name in ("sensor", "scene"):
            try:
                getattr(self, name).validate()
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None
        _check_fields(self)
        _check(
            self.cache_dir is None or (isinstance(self.cache_dir, str) and bool(self.cache_dir)),
            "cache_dir",
            "None or a non-empty path string",
            self.cache_dir,
        )

    def num_frames(self, split: str) -> int:
        """The number of frames of ``split`` (``"train"`` or ``"val"``)."""
        check_split(split)
        return self.train_frames if split == "train" else self.val_frames

    @classmethod
    def preset(cls, name: str, **overrides) -> SyntheticConfig:
        """A dataset preset (``"waymo"``, ``"kitti"``, ``"tiny"``) with fields replaced by
        ``overrides`` (e.g. ``train_frames=100``, ``sensor=SensorConfig.tiny()``)."""
        if name not in DATASET_PRESETS:
            raise ValueError(f"unknown synthetic preset {name!r}; expected one of {sorted(DATASET_PRESETS)}")
        sensor_name, scene_name = DATASET_PRESETS[name]
        base = cls(sensor=SENSOR_PRESETS[sensor_name](), scene=SCENE_PRESETS[scene_name]())
        return replace(base, **overrides) if overrides else base

    # What the dataset yields (pillar_od.data.config): intensity in [0, 1] and elongation,
    # in a vehicle frame whose origin is on the ground below the sensor.
    point_features = ("intensity", "elongation")
    intensity_scale = 1.0
    origin_height = 0.0
    bin_columns = None  # generated, no point files

    def build(self, split: str) -> Dataset:
        """The frames of ``split`` (``"train"`` or ``"val"``)."""
        from .dataset import SyntheticDataset  # the dataset module imports this one

        return SyntheticDataset(self, split)

    def cache_key(self) -> str:
        """A hex digest of everything that changes generated frames: the generator version,
        every sensor and scene field and the seed (not the split sizes or the cache dir)."""
        payload = {
            "version": GENERATOR_VERSION,
            "sensor": asdict(self.sensor),
            "scene": asdict(self.scene),
            "seed": self.seed,
        }
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:20]


def _preset(presets: dict, kind: str, name: str):
    if name not in presets:
        raise ValueError(f"unknown {kind} preset {name!r}; expected one of {sorted(presets)}")
    return presets[name]()


def check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
