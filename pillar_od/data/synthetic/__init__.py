"""The built-in synthetic LiDAR dataset: a simulated spinning LiDAR over procedurally
generated street scenes, with exact labels. The project's default data for training, tests
and benchmarks; no download needed.

    from pillar_od.data.synthetic import SyntheticConfig, SyntheticDataset
    config = SyntheticConfig.preset("tiny")          # or "waymo", "kitti"
    train = SyntheticDataset(config, "train")
    frame = train[0]                                 # a pillar_od.data.Frame

Modules, one job each: ``config`` (dataclasses and presets), ``sensor`` (ray pattern),
``ground`` (height field), ``primitives`` (boxes and ellipsoids), ``objects`` (vehicles,
people and distractors built from primitives), ``scene`` (Scene, Road, SceneBuilder for
hand-made scenes), ``layout`` (procedural streets), ``footprints`` (collision-free
placement), ``raycast`` (nearest hits), ``returns`` (noise, dropout, intensity, elongation),
``generate`` (one frame end to end), ``cache`` (disk cache), ``dataset`` (the Dataset),
``portable_math`` (machine-independent sine and cosine).
"""

from .config import GENERATOR_VERSION, SPLITS, SceneConfig, SensorConfig, SyntheticConfig
from .dataset import SyntheticDataset
from .generate import Scan, frame_from_scan, frame_rng, generate_frame, scan_scene
from .ground import GroundSurface
from .layout import generate_scene
from .scene import Road, Scene, SceneBuilder
from .sensor import RayPattern, ray_pattern

__all__ = [
    "GENERATOR_VERSION",
    "SPLITS",
    "GroundSurface",
    "RayPattern",
    "Road",
    "Scan",
    "Scene",
    "SceneBuilder",
    "SceneConfig",
    "SensorConfig",
    "SyntheticConfig",
    "SyntheticDataset",
    "frame_from_scan",
    "frame_rng",
    "generate_frame",
    "generate_scene",
    "ray_pattern",
    "scan_scene",
]
