"""The configuration of a PillarOD model and its training, as typed dataclasses.

Every default is the paper's value (Wang et al., ECCV 2020, and its released code where
the paper is silent). Presets in ``configs/*.yaml`` hold only overrides of these defaults;
``--set a.b=value`` overrides single keys on the command line. Everything is validated as
it is applied (see :mod:`pillar_od.configtools`), and the resolved config is saved beside
every checkpoint and inside it.

    cfg = load_config("configs/synthetic_tiny.yaml", ["train.steps=100"])
    cfg.model.backbone.channels        # (128, 128, 256) unless overridden

Grid convention (``docs/conventions.md``): a grid is (range minimum, cell size, shape). In cell units,
cell (row r, column c) covers [c, c+1) x [r, r+1) and its feature sits at (c + 0.5, r + 0.5);
the column is the first coordinate (x for BEV, azimuth for the cylindrical view).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import yaml

# ConfigError is part of this module's API (callers import it from here with load_config).
from .configtools import ConfigError as ConfigError
from .configtools import apply_overrides, merge_overrides, named_yaml, read_yaml, to_dict
from .data.config import DataConfig
from .data.frame import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

CLASS_TYPES = {"vehicle": TYPE_VEHICLE, "pedestrian": TYPE_PEDESTRIAN, "sign": TYPE_SIGN, "cyclist": TYPE_CYCLIST}

# Per-class defaults: box size prior (l, w, h) in metres and the NMS 3D IoU threshold
# (paper: 0.7 vehicle, 0.2 pedestrian; cyclist and sign follow the pedestrian's small boxes).
CLASS_DEFAULTS = {
    "vehicle": ((4.5, 2.0, 1.6), 0.7),
    "pedestrian": ((0.6, 0.8, 1.8), 0.2),
    "cyclist": ((1.8, 0.6, 1.8), 0.2),
    "sign": ((0.2, 0.6, 0.6), 0.2),
}
# The anchor head's matching thresholds per class, (positive, negative) BEV IoU: PointPillars'
# 0.6 / 0.45 for cars, 0.5 / 0.35 for pedestrians and cyclists (pillar_od.task.anchor).
ANCHOR_IOU_DEFAULTS = {"vehicle": (0.6, 0.45), "pedestrian": (0.5, 0.35), "cyclist": (0.5, 0.35), "sign": (0.5, 0.35)}


def _positive(name: str, value: float):
    if not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a positive number, got {value}")


def _positive_counts(config, *names: str) -> None:
    """Raises unless each named field of ``config`` is at least 1 (``"x_bins and z_bins must be
    positive, got 512, 0"``)."""
    values = [getattr(config, name) for name in names]
    if min(values) < 1:
        raise ValueError(f"{' and '.join(names)} must be positive, got {', '.join(map(str, values))}")


def _check_rows_over_z(grid, columns: str) -> None:
    """The checks of a view grid whose rows cover ``grid.z_range`` (metres, low < high) in
    ``grid.z_bins`` rows and whose columns number ``getattr(grid, columns)``."""
    _range("z_range", grid.z_range)
    _positive_counts(grid, columns, "z_bins")


def _one_of(name: str, value: str, known) -> None:
    if value not in known:
        close = difflib.get_close_matches(value, list(known), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"{name} must be one of {sorted(known)}, got {value!r}{hint}")


def _upsample_kernel(name: str, value: int):
    if value < 0 or (value > 0 and value % 2 == 0):
        raise ValueError(f"{name} must be 0 (the upsampling factor) or an odd kernel size, got {value}")


def _range(name: str, value: tuple[float, float]):
    if not (math.isfinite(value[0]) and math.isfinite(value[1]) and value[0] < value[1]):
        raise ValueError(f"{name} must be (low, high) with low < high, got {list(value)}")


@dataclass(frozen=True)
class ClassConfig:
    """One class the model detects (one classification channel).

    ``size`` and ``nms_iou`` default to the class's values in ``CLASS_DEFAULTS``;
    ``anchor_iou`` (the anchor head's (positive, negative) matching IoU) to
    ``ANCHOR_IOU_DEFAULTS``.
    """

    name: Literal["vehicle", "pedestrian", "cyclist", "sign"] = "vehicle"
    size: tuple[float, float, float] | None = None  # size prior (l, w, h), metres
    center_z: float = 0.0  # prior of the box centre height, metres (regression is relative to it)
    nms_iou: float | None = None  # 3D IoU above which NMS suppresses a lower-scoring box
    # Anchor head only: an anchor is positive at BEV IoU >= anchor_iou[0] with a box of this
    # class, negative below anchor_iou[1], ignored between.
    anchor_iou: tuple[float, float] | None = None

    def __post_init__(self):
        size, iou = CLASS_DEFAULTS[self.name]
        if self.size is None:
            object.__setattr__(self, "size", size)
        if self.nms_iou is None:
            object.__setattr__(self, "nms_iou", iou)
        if self.anchor_iou is None:
            object.__setattr__(self, "anchor_iou", ANCHOR_IOU_DEFAULTS[self.name])

    def rebase(self, overrides) -> ClassConfig:
        """Renaming the class restarts from the new class's defaults (size, NMS IoU)."""
        name = overrides.get("name", self.name)
        return self if name == self.name or name not in CLASS_DEFAULTS else ClassConfig(name=name)

    @property
    def type_id(self) -> int:
        """The Waymo object type id (1 vehicle, 2 pedestrian, 3 sign, 4 cyclist)."""
        return CLASS_TYPES[self.name]

    def validate(self):
        assert self.size is not None and self.nms_iou is not None  # filled in __post_init__
        for i, s in enumerate(self.size):
            _positive(f"size[{i}]", s)
        if not 0.0 <= self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou must lie in [0, 1], got {self.nms_iou}")
        assert self.anchor_iou is not None  # filled in __post_init__
        positive, negative = self.anchor_iou
        if not 0.0 <= negative <= positive <= 1.0:
            raise ValueError(
                f"anchor_iou must be (positive, negative) with 0 <= negative <= positive <= 1, got {list(self.anchor_iou)}"
            )


@dataclass(frozen=True)
class BevGridConfig:
    """The bird's-eye-view grid: the BEV view's pillars and the backbone's input canvas.

    Points outside ``x_range`` x ``y_range`` are ignored by the model; the BEV view's pillars
    hold the points within ``z_range``, the other views those within their own z ranges
    (the model keeps the union; ``PillarOD.in_range``). ``shape``
    is (rows, columns) = (cells along y, cells along x).
    """

    x_range: tuple[float, float] = (-75.2, 75.2)
    y_range: tuple[float, float] = (-75.2, 75.2)
    z_range: tuple[float, float] = (-3.0, 3.0)
    shape: tuple[int, int] = (512, 512)

    def validate(self):
        _range("x_range", self.x_range)
        _range("y_range", self.y_range)
        _range("z_range", self.z_range)
        if min(self.shape) < 1:
            raise ValueError(f"shape must be positive, got {list(self.shape)}")


@dataclass(frozen=True)
class CylindricalGridConfig:
    """The cylindrical view's grid: columns over azimuth [-pi, pi), rows over z."""

    azimuth_bins: int = 2560
    z_range: tuple[float, float] = (-3.0, 7.0)
    z_bins: int = 100

    def validate(self):
        _check_rows_over_z(self, columns="azimuth_bins")


@dataclass(frozen=True)
class SphericalGridConfig:
    """The spherical view's grid (MVF's view; paper Table 4): columns over azimuth
    [-pi, pi), rows over the inclination from +z, both about the sensor at
    ``(0, 0, sensor_height)``.

    ``sensor_height`` is the LiDAR's height above the frame origin: 2.0 m is the synthetic
    sensors' ``mount_height`` (their origin is on the ground) and close to Waymo's top
    LiDAR in its vehicle frame; use 0 for frames whose origin is the sensor (KITTI's LiDAR
    frame). ``inclination_range_deg`` (degrees from +z, 90 = horizontal) covers the
    synthetic Waymo-like sensor's beams, +2.4 to -17.6 degrees of elevation (87.6..107.6
    here), with 1.6 and 2.4 degrees to spare for jitter and the ground's bumps; the tiny
    sensor's +2..-16 fits inside. The paper's (0.485 pi, 0.55 pi) = (87.3, 99) would cut
    every beam below -9 degrees (28 of the 64: the near ground and the lower halves of
    nearby cars). 80 rows of 0.30 degrees, finer than the beams' 0.32 degree spacing, give
    every beam a row of its own. For KITTI's HDL-64E (down to -24.8 degrees, sensor at the
    origin) use ``sensor_height: 0`` and a range reaching 116 degrees.
    """

    azimuth_bins: int = 2560
    inclination_range_deg: tuple[float, float] = (86.0, 110.0)
    inclination_bins: int = 80
    sensor_height: float = 2.0

    def validate(self):
        _range("inclination_range_deg", self.inclination_range_deg)
        lo, hi = self.inclination_range_deg
        if lo < 0 or hi > 180:
            raise ValueError(f"inclination_range_deg must lie in [0, 180] degrees from +z, got {[lo, hi]}")
        _positive_counts(self, "azimuth_bins", "inclination_bins")
        if not math.isfinite(self.sensor_height):
            raise ValueError(f"sensor_height must be a finite number of metres, got {self.sensor_height}")


@dataclass(frozen=True)
class XzGridConfig:
    """The XZ view's grid (paper Table 4): columns over x (the BEV grid's ``x_range``),
    rows over z; points with y >= 0 and y < 0 have separate pillars (two stacked halves of
    ``z_bins`` rows each)."""

    x_bins: int = 512
    z_range: tuple[float, float] = (-3.0, 3.0)
    z_bins: int = 60

    def validate(self):
        _check_rows_over_z(self, columns="x_bins")


@dataclass(frozen=True)
class DecorationConfig:
    """Per-point input features besides x, y, z and the sensor features (intensity,
    elongation), computed from the pillar statistics of every view in ``views``.

    ``layout`` picks the feature set (:mod:`pillar_od.model.decoration` documents each):

    - ``"compact"`` (ours, the default): per view, as enabled by the four flags below, the
      offset to the pillar centre in metres (2), the offset to the pillar mean of x, y, z
      (3), log(1 + points in the pillar) (1) and the 6 distinct entries of the pillar's
      x, y, z covariance. 29 features with both views.
    - ``"release"``: the authors' released code's 46 features: per view, statistics in the
      view's own frame (x, y, z for BEV; azimuth, z, range for the cylindrical view): those
      frame coordinates (cylindrical only: BEV's are x, y, z), the offset to the voxel
      centre (3), the point count (1), the offset to the pillar mean (3), the full 3 x 3
      covariance (9) and the pillar mean (3). The four flags must keep their defaults.

    ``views`` names the views whose pillars decorate the points; ``None`` (the default)
    means ``ModelConfig.views``. It is independent of the views that run a CNN, so that a
    PointPillars-like model (no view CNNs) can still decorate with BEV statistics.
    """

    layout: Literal["compact", "release"] = "compact"
    views: tuple[Literal["bev", "cyv", "spv", "xz"], ...] | None = None
    center_offsets: bool = True  # offset to the centre of the point's pillar (2 values)
    mean_offsets: bool = True  # offset to the mean of its pillar's points (x, y, z)
    point_count: bool = True  # log(1 + points in its pillar)
    covariance: bool = True  # the 6 entries of its pillar's x, y, z covariance

    def validate(self):
        if self.views is not None and len(set(self.views)) != len(self.views):
            raise ValueError(f"views must not repeat, got {list(self.views)}")
        if self.layout == "release":
            off = [f for f in ("center_offsets", "mean_offsets", "point_count", "covariance") if not getattr(self, f)]
            if off:
                raise ValueError(
                    f"layout 'release' has a fixed feature set; {', '.join(off)} select features of "
                    "layout 'compact' only (leave them true, or use layout 'compact')"
                )


@dataclass(frozen=True)
class ViewNetConfig:
    """Per-view CNN: ResNet stages at ``strides``, each upsampled back to the view's full
    resolution and concatenated (``len(strides) * upsample_channels`` channels), optionally
    fused by a 3x3 convolution to ``fuse_channels`` before the points gather them.

    The released code's view CNN (docs/fidelity.md) differs from ours in four keys, each a
    choice here: its second stage reads the input canvas, not the first stage's output
    (``second_stage_from_input``); it upsamples with 3x3 transposed convolutions
    (``upsample_kernel: 3``) without BN or ReLU and keeps the stride-1 stage as is
    (``upsample_bn_relu: false``); and it fuses the 384 concatenated channels with a 3x3
    convolution (with bias, no BN or ReLU) to 128 (``fuse_channels: 128``).
    """

    embed_channels: int = 128  # per-view point embedding scattered into the canvas
    channels: int = 128
    blocks: int = 1  # ResNet basic blocks per stage
    strides: tuple[int, ...] = (1, 2, 2)
    upsample_channels: int = 128
    # Transposed-convolution kernel of the upsampling; 0: the upsampling factor (cells
    # never overlap; a 1x1 convolution at factor 1). The release: 3.
    upsample_kernel: int = 0
    # BN + ReLU after each upsampling (ours); false: a linear upsampling, and the stride-1
    # stage's output passes unchanged when its width is upsample_channels (the release).
    upsample_bn_relu: bool = True
    # 0: hand the concatenation to the points; > 0: a 3x3 convolution to this width first.
    fuse_channels: int = 0
    # The second stage reads the input canvas instead of the first stage's output.
    second_stage_from_input: bool = False

    @property
    def out_channels(self) -> int:
        """Channels per point that the gather hands to the fusion layer."""
        return self.fuse_channels or len(self.strides) * self.upsample_channels

    def validate(self):
        if min(self.embed_channels, self.channels, self.blocks, self.upsample_channels) < 1:
            raise ValueError("embed_channels, channels, blocks and upsample_channels must be positive")
        if not self.strides or min(self.strides) < 1:
            raise ValueError(f"strides must be positive integers, got {list(self.strides)}")
        _upsample_kernel("upsample_kernel", self.upsample_kernel)
        if self.fuse_channels < 0:
            raise ValueError(f"fuse_channels must be >= 0 (0: no fusing convolution), got {self.fuse_channels}")
        if self.second_stage_from_input and len(self.strides) < 2:
            raise ValueError("second_stage_from_input needs at least two stages (strides)")


@dataclass(frozen=True)
class BackboneConfig:
    """The PointPillars BEV backbone: block i has ``layers[i]`` 3x3 convolutions with
    ``channels[i]`` channels, the first at ``strides[i]``; its output is upsampled by
    ``upsample_strides[i]`` (transposed conv) to ``upsample_channels[i]``; all are
    concatenated at the common output stride."""

    layers: tuple[int, ...] = (4, 6, 6)
    channels: tuple[int, ...] = (128, 128, 256)
    strides: tuple[int, ...] = (2, 1, 2)
    upsample_strides: tuple[int, ...] = (1, 1, 2)
    upsample_channels: tuple[int, ...] = (128, 128, 128)  # the release: (128, 128, 256)
    # Transposed-convolution kernel of the upsampling; 0: the upsampling factor (cells
    # never overlap; a 1x1 convolution at factor 1). The release: 3 (a 3x3 convolution at
    # factor 1).
    upsample_kernel: int = 0
    # 0: the concatenation is the output; > 0: a 3x3 conv + BN + ReLU to this width after
    # it (the release: 256).
    post_concat_channels: int = 0

    @property
    def out_channels(self) -> int:
        """Channels of the backbone's output (the heads' input)."""
        return self.post_concat_channels or sum(self.upsample_channels)

    @property
    def output_stride(self) -> int:
        """Output cell size over input cell size."""
        return self.strides[0] // self.upsample_strides[0]

    def validate(self):
        n = len(self.layers)
        lengths = {len(self.channels), len(self.strides), len(self.upsample_strides), len(self.upsample_channels)}
        if n == 0 or lengths != {n}:
            raise ValueError(
                "layers, channels, strides, upsample_strides and upsample_channels must have one entry "
                f"per block, got lengths {n}, {len(self.channels)}, {len(self.strides)}, "
                f"{len(self.upsample_strides)}, {len(self.upsample_channels)}"
            )
        for name in ("layers", "channels", "strides", "upsample_strides", "upsample_channels"):
            if min(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {list(getattr(self, name))}")
        _upsample_kernel("upsample_kernel", self.upsample_kernel)
        if self.post_concat_channels < 0:
            raise ValueError(f"post_concat_channels must be >= 0 (0: none), got {self.post_concat_channels}")
        stride = 1
        outputs = []
        for s, u in zip(self.strides, self.upsample_strides):
            stride *= s
            if stride % u:
                raise ValueError(f"upsample_strides {list(self.upsample_strides)} do not divide the block strides")
            outputs.append(stride // u)
        if len(set(outputs)) != 1:
            raise ValueError(
                f"every block must reach the same output stride after upsampling, got {outputs} "
                f"(strides {list(self.strides)}, upsample_strides {list(self.upsample_strides)})"
            )


@dataclass(frozen=True)
class HeadConfig:
    """The detection head and how it writes boxes (:mod:`pillar_od.task`).

    ``type`` picks the head (a key of ``pillar_od.task.HEAD_TYPES``): ``"pillar"``, the
    paper's per-cell prediction; ``"anchor"``, PointPillars' and MVF's anchors (two headings
    per class per output cell, matched by BEV IoU with ``ClassConfig.anchor_iou``);
    ``"point"``, a prediction per LiDAR point (the paper's Table 3). The pillar and anchor
    branches are ``layers`` 3x3 conv + BN + ReLU of ``width`` channels (the paper's text says
    128, its Table 7 and the release 256; the default follows the text, the faithful preset
    sets 256; docs/fidelity.md); the point head's are ``layers`` Linear + BN +
    ReLU of ``width`` channels on the features gathered to each point.

    ``heading`` is a heading form of :mod:`pillar_od.task.heading`: ``"direct"`` (the paper's
    SmoothL1 on the wrapped angle difference), ``"sincos"``, ``"axis_sincos"`` (the box axis
    from the double angle, then the direction), or ``"release_sin"`` (the release's
    SmoothL1(sin(difference)), which cannot tell front from back). The default was chosen by
    measurement (docs/results.md). ``position_scale`` divides the x, y offsets
    (:mod:`pillar_od.task.box_coder`): ``"diagonal"`` (the prior's BEV diagonal), ``"size"``
    (l_p, w_p, as the release) or ``"metres"`` (the paper's equations).
    """

    type: str = "pillar"
    width: int = 128
    layers: int = 4
    heading: str = "sincos"
    position_scale: Literal["diagonal", "size", "metres"] = "diagonal"
    # What the box centre height is regressed from: the class prior's z ("prior", the paper
    # and the release) or the highest return over the output cell less half the prior's
    # height ("points_top"); see pillar_od.task.box_coder.
    z_reference: Literal["prior", "points_top"] = "prior"
    # Whether the head sees the LiDAR's height map (highest and lowest return per output
    # cell and over the roof's and the ground's neighbourhoods) beside the backbone's
    # features; see pillar_od.task.pillar.height_features.
    height_features: bool = False
    # Whether the head also predicts the 3D IoU of each cell's box with its object and ranks
    # the boxes by class probability and predicted IoU together (decode.iou_score_weight).
    iou_score: bool = False

    def validate(self):
        # The registries live with the task code; imported here, once the config is loaded.
        from .task import HEAD_TYPES
        from .task.heading import HEADING_CODERS

        _one_of("type", self.type, HEAD_TYPES)
        _one_of("heading", self.heading, HEADING_CODERS)
        if self.width < 1 or self.layers < 0:
            raise ValueError(f"width must be positive and layers non-negative, got {self.width}, {self.layers}")
        if self.iou_score and self.type != "pillar":
            raise ValueError(f"iou_score is implemented for the pillar head only, not {self.type!r}")
        if self.height_features and self.type != "pillar":
            raise ValueError(f"height_features is implemented for the pillar head only, not {self.type!r}")
        if self.z_reference != "prior" and self.type != "pillar":
            raise ValueError(
                f"z_reference={self.z_reference!r} is implemented for the pillar head only, not {self.type!r}"
            )


MODEL_PRESET_DIR = CONFIG_DIR / "models"


@dataclass(frozen=True)
class ModelConfig:
    """The network (paper §3-4, Table 7). ``model: {preset: narrow, ...}`` (or ``--set
    model.preset=narrow``) applies ``configs/models/narrow.yaml`` to the current model
    config before the other keys (:meth:`preset_overrides`)."""

    classes: tuple[ClassConfig, ...] = (ClassConfig(),)
    point_features: int = 2  # sensor features after x, y, z (intensity, elongation)
    # bev, cyv: the paper's model; spv (spherical, MVF's) and xz for the view ablations.
    views: tuple[Literal["bev", "cyv", "spv", "xz"], ...] = ("bev", "cyv")
    grid: BevGridConfig = field(default_factory=BevGridConfig)
    cylindrical: CylindricalGridConfig = field(default_factory=CylindricalGridConfig)
    spherical: SphericalGridConfig = field(default_factory=SphericalGridConfig)
    xz: XzGridConfig = field(default_factory=XzGridConfig)
    interpolation: Literal["bilinear", "nearest"] = "bilinear"
    decoration: DecorationConfig = field(default_factory=DecorationConfig)
    pointnet_channels: int = 128
    view_net: ViewNetConfig = field(default_factory=ViewNetConfig)
    pointwise_channels: int = 128  # the parallel point-wise branch (one FC layer)
    # What the point-wise branch reads: the decorated points ("decorated", ours) or the
    # PointNet's output ("pointnet", the release). The paper says only "a parallel PointNet
    # with one fully-connected layer".
    pointwise_input: Literal["decorated", "pointnet"] = "decorated"
    fusion_channels: int = 128  # fused point features scattered into the BEV canvas
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    # BatchNorm of every layer, in torch's convention (running = (1 - m) running + m batch):
    # torch's defaults 0.1 / 1e-5; the release used Keras's, momentum 0.99 there = 0.01
    # here, eps 1e-3.
    bn_momentum: float = 0.1
    bn_eps: float = 1e-5
    # Weight initialisation of every convolution and linear layer outside the heads:
    # "torch" (its defaults: Kaiming-uniform with a = sqrt(5), i.e. U(+-1/sqrt(fan_in)), and
    # uniform biases) or "he_uniform" (the release's Keras he_uniform, U(+-sqrt(6/fan_in)),
    # zero biases). The heads keep their own initialisation (prior-probability bias).
    init: Literal["torch", "he_uniform"] = "torch"

    @classmethod
    def preset_overrides(cls, name: str) -> dict:
        """The overrides of the named model preset, ``configs/models/<name>.yaml``."""
        path = MODEL_PRESET_DIR / f"{name}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in MODEL_PRESET_DIR.glob("*.yaml"))
            raise ValueError(f"no model preset {name!r}; known model presets: {', '.join(known)}")
        return read_yaml(path)

    @property
    def view_shapes(self) -> dict[str, tuple[int, int]]:
        """(rows, columns) of each view's grid (the XZ view's two halves stacked)."""
        return {
            "bev": self.grid.shape,
            "cyv": (self.cylindrical.z_bins, self.cylindrical.azimuth_bins),
            "spv": (self.spherical.inclination_bins, self.spherical.azimuth_bins),
            "xz": (2 * self.xz.z_bins, self.xz.x_bins),
        }

    def validate(self):
        if not self.classes:
            raise ValueError("classes must name at least one class")
        names = [c.name for c in self.classes]
        if len(set(names)) != len(names):
            raise ValueError(f"classes must not repeat, got {names}")
        if len(set(self.views)) != len(self.views):
            raise ValueError(f"views must not repeat, got {list(self.views)}")
        if self.point_features < 0:
            raise ValueError(f"point_features must be >= 0, got {self.point_features}")
        if min(self.pointnet_channels, self.pointwise_channels, self.fusion_channels) < 1:
            raise ValueError("pointnet_channels, pointwise_channels and fusion_channels must be positive")
        if not 0.0 <= self.bn_momentum <= 1.0:
            raise ValueError(f"bn_momentum must lie in [0, 1] (torch's convention), got {self.bn_momentum}")
        _positive("bn_eps", self.bn_eps)
        view_stride = math.prod(self.view_net.strides)
        for view in self.views:
            h, w = self.view_shapes[view]
            if view == "xz":
                h //= 2  # each half runs through the view network on its own
            if h % view_stride or w % view_stride:
                raise ValueError(
                    f"the {view} grid {h} x {w} must be divisible by the view network's total stride {view_stride}"
                )
        total = math.prod(self.backbone.strides)
        h, w = self.grid.shape
        if h % total or w % total:
            raise ValueError(f"grid.shape {[h, w]} must be divisible by the backbone's total stride {total}")

    @property
    def output_stride(self) -> int:
        return self.backbone.output_stride


@dataclass(frozen=True)
class LossConfig:
    """Focal loss on every output cell and SmoothL1 on the positive ones, each divided by
    the number of positive cells (the released code summed them unnormalised)."""

    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_sigma: float = 3.0
    cls_weight: float = 1.0
    reg_weight: float = 1.0
    # Boxes with fewer LiDAR points than this are not learnt: their cells count neither as
    # positive nor as negative (the evaluator drops boxes without points likewise).
    min_box_points: int = 1
    # The pillar head's positives: cells whose centre lies inside each learnable box scaled
    # by this fraction in length and width about its centre. 1 is the paper's and the
    # release's rule (every cell inside the box); below 1 the cells of the box's outer ring
    # are negatives (FCOS's centre sampling), so that cells far from the centre are not
    # taught to score high while regressing a distant centre. A box whose core holds no
    # cell centre keeps the cell holding its centre (as a small box does at 1). Pillar head
    # only: the anchor head matches by IoU, and a point head's LiDAR points lie on a box's
    # surface, near its edges, so a central region would leave it few foreground points.
    center_region: float = 1.0
    # Per regressed value weights of the SmoothL1 term: the six offsets (dx, dy, dz, dl, dw,
    # dh; the heading's values then weigh 1) or every value (those, then the heading form's);
    # empty: all 1.
    code_weights: tuple[float, ...] = ()
    # Weight of the IoU branch's cross-entropy (model.head.iou_score).
    iou_weight: float = 1.0

    def validate(self):
        if not 0.0 <= self.focal_alpha <= 1.0:
            raise ValueError(f"focal_alpha must lie in [0, 1], got {self.focal_alpha}")
        for name in ("focal_gamma", "cls_weight", "reg_weight", "iou_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        _positive("smooth_l1_sigma", self.smooth_l1_sigma)
        if not 0.0 < self.center_region <= 1.0:
            raise ValueError(f"center_region must lie in (0, 1], got {self.center_region}")
        if any(not (w >= 0 and math.isfinite(w)) for w in self.code_weights):
            raise ValueError(f"code_weights must be finite and >= 0, got {list(self.code_weights)}")


@dataclass(frozen=True)
class DecodeConfig:
    """From output maps to boxes: threshold, top-k, rotated NMS per class, keep."""

    score_threshold: float = 0.05
    pre_nms_top_k: int = 4096
    max_boxes: int = 200
    nms_iou_type: Literal["3d", "bev"] = "3d"
    # When set, each kept box becomes the score-weighted mean of the candidates within this
    # BEV IoU of it (weighted box fusion; pillar_od.task.decode.fuse_boxes); None: plain NMS.
    box_fusion_iou: float | None = None
    # With model.head.iou_score: a box's score is p_class^(1 - w) * p_iou^w.
    iou_score_weight: float = 0.5

    def validate(self):
        if not 0.0 <= self.iou_score_weight <= 1.0:
            raise ValueError(f"iou_score_weight must lie in [0, 1], got {self.iou_score_weight}")
        if self.box_fusion_iou is not None and not 0.0 < self.box_fusion_iou <= 1.0:
            raise ValueError(f"box_fusion_iou must lie in (0, 1] or be null, got {self.box_fusion_iou}")
        if not 0.0 <= self.score_threshold < 1.0:
            raise ValueError(f"score_threshold must lie in [0, 1), got {self.score_threshold}")
        if self.pre_nms_top_k < 1 or self.max_boxes < 1:
            raise ValueError("pre_nms_top_k and max_boxes must be positive")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (paper: Adam, lr 3e-4 warmed up linearly to 3e-3 in 5 of 75 epochs, then
    cosine to 3e-6; EMA 0.999 of the weights for evaluation)."""

    batch_size: int = 2  # frames per process (per GPU)
    epochs: int = 75
    steps: int | None = None  # when set, the schedule counts steps instead of epochs
    warmup_epochs: float = 5.0
    warmup_steps: int | None = None  # when set, overrides warmup_epochs
    lr_start: float = 3e-4
    lr_peak: float = 3e-3
    lr_end: float = 3e-6
    # Larger batches: lr_start, lr_peak and lr_end are tuned for a global batch (frames per
    # step over all processes) of lr_reference_batch; "linear" multiplies them by
    # global / reference, "sqrt" by its square root (the usual rule for Adam), "none" keeps
    # them (learning_rates() says what a run uses; the log's first line shows it).
    lr_scaling: Literal["none", "linear", "sqrt"] = "none"
    lr_reference_batch: int = 2
    weight_decay: float = 0.0
    grad_clip_norm: float = 10.0  # 0 disables clipping
    ema_decay: float = 0.999
    amp: Literal["auto", "bf16", "fp16", "off"] = "auto"  # auto: bf16 if supported, else fp16 on CUDA
    channels_last: bool = True
    # torch.compile of the dense networks (view CNNs, backbone, heads; PillarOD.compile_dense):
    # the first steps compile (a minute or more), later ones run fused kernels.
    compile: bool = False
    # torch.compile's mode for train.compile: "reduce-overhead" also replays the dense
    # networks' kernels as CUDA graphs (their canvases have fixed shapes), which removes
    # their launches from the host's share of the step; "max-autotune-no-cudagraphs" tunes
    # Inductor's kernels first (minutes more compilation). See docs/benchmarks.md.
    compile_mode: Literal["default", "reduce-overhead", "max-autotune-no-cudagraphs"] = "default"
    # torch.compile of the per-point MLPs (PillarOD.compile_point_mlps), for dynamic point
    # counts and in torch.compile's default mode whatever compile_mode says (a CUDA graph
    # would be recorded for every new point count). Independent of train.compile.
    compile_point_mlps: bool = False
    # cuDNN times its convolution algorithms for each shape it meets and keeps the fastest
    # (CUDA only): the canvases have fixed shapes, so the search runs once in the first steps.
    # Off by default until measured (docs/benchmarks.md): the choice may differ between
    # runs, so two runs (or a run and its resumed piece) need not agree bit for bit.
    cudnn_benchmark: bool = False
    # The view CNNs' upsampled branches normalised by one op that writes their concatenation
    # (pillar_ext.batch_norm_relu_cat), multiplied by the fusion's first layer as one matrix
    # product instead of one per branch summed (pillar_od.model.layers.normalised_cell_linear).
    # Where the fused batch norm applies (CUDA training) and the fusion's first layer acts
    # before the gather; the same result up to float rounding. Off by default until measured
    # on a GPU (docs/benchmarks.md).
    branch_norm_cat: bool = False
    # The view CNNs' basic blocks' second batch norm, shortcut sum and ReLU as one op
    # (pillar_ext.batch_norm_add_relu, pillar_od.model.layers.batch_norm_add_relu_2d) where
    # the fused batch norm applies (CUDA training), instead of torch's (Inductor's) batch
    # norm, sum and ReLU; the same result up to float rounding. Off by default until
    # measured on a GPU (docs/benchmarks.md).
    fused_residual_norm: bool = False
    # The detection task's targets assigned in the DataLoader's workers, on the CPU, for
    # the tasks whose targets do not depend on the forward (DetectionTask.
    # targets_before_forward): the step then launches none of their kernels and has no
    # host synchronisation for them (the count of positives). Only with data.num_workers
    # > 0; without workers the step assigns them, on its device. The workers pay for it:
    # one core's 7 ms (pillar head) to 30 ms (anchor head) per Waymo-like frame, against
    # 80-160 ms to generate one (this project's 2-core CPU machine, 2026-12-24).
    targets_in_loader: bool = True
    # The points the detector would drop (out of range) dropped in the DataLoader's workers,
    # by the model's own predicate (pillar_od.model.PointRange), so the forward skips its
    # crop and the read-back of the kept count: the step's last host synchronisation. Only
    # with data.num_workers > 0. The same points either way (the predicate rounds the same
    # on every device).
    crop_in_loader: bool = True
    seed: int = 0
    log_every: int = 20  # steps between log lines (JSONL, TensorBoard)
    checkpoint_every: int = 1000  # steps between checkpoints (and always at the end)
    eval_every_epochs: int = 0  # 0: evaluate at the end only
    # Training-time budget of the whole run in minutes, resumed pieces included (the
    # checkpoint carries the time so far). At step ``calibration_steps``, and then every 5%
    # of the steps, the average pace decides the schedule's length: at most the configured
    # steps, fewer when they would not fit, so that the cosine still ends at lr_end within
    # the budget. Training stops (with a checkpoint) at the budget in any case.
    # (pillar_od.schedule.TimeBudget)
    max_minutes: float | None = None
    calibration_steps: int = 50
    evaluate: bool = True  # evaluate on the validation split at the end
    val_pictures: int = 4  # validation frames drawn in BEV with ground truth and predictions
    cpu_threads: int = 0  # torch intra-op threads on the CPU (0: torch's default)

    def learning_rates(self, world_size: int = 1) -> tuple[float, float, float]:
        """``(lr_start, lr_peak, lr_end)`` after ``lr_scaling`` for ``world_size`` processes
        of ``batch_size`` frames each."""
        ratio = self.batch_size * world_size / self.lr_reference_batch
        factor = {"none": 1.0, "linear": ratio, "sqrt": ratio**0.5}[self.lr_scaling]
        return self.lr_start * factor, self.lr_peak * factor, self.lr_end * factor

    def validate(self):
        if self.batch_size < 1 or self.epochs < 1:
            raise ValueError("batch_size and epochs must be positive")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be positive when set, got {self.steps}")
        if self.warmup_epochs < 0 or (self.warmup_steps is not None and self.warmup_steps < 0):
            raise ValueError("warmup_epochs and warmup_steps must be >= 0")
        for name in ("lr_start", "lr_peak", "lr_end"):
            _positive(name, getattr(self, name))
        if self.lr_reference_batch < 1:
            raise ValueError(f"lr_reference_batch must be positive, got {self.lr_reference_batch}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        if self.grad_clip_norm < 0 or self.weight_decay < 0:
            raise ValueError("grad_clip_norm and weight_decay must be >= 0")
        if self.log_every < 1 or self.checkpoint_every < 1 or self.eval_every_epochs < 0:
            raise ValueError("log_every and checkpoint_every must be positive, eval_every_epochs >= 0")
        if self.cpu_threads < 0 or self.val_pictures < 0:
            raise ValueError("cpu_threads and val_pictures must be >= 0")
        if self.calibration_steps < 1:
            raise ValueError(f"calibration_steps must be positive, got {self.calibration_steps}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ValueError(f"max_minutes must be positive when set, got {self.max_minutes}")
        if self.compile_mode != "default" and not self.compile:
            raise ValueError(f"compile_mode {self.compile_mode!r} applies to train.compile=true, which is off")


@dataclass(frozen=True)
class Config:
    """The whole run: model, loss, decoding, data and training."""

    name: str = "pillar_od"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self):
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"name must be a plain directory name, got {self.name!r}")
        features = self.data.source.point_features  # the dataset says what it yields
        if self.model.point_features != len(features):
            raise ValueError(
                f"model.point_features is {self.model.point_features} but the {self.data.dataset} dataset "
                f"yields {len(features)} point feature(s) after x, y, z ({', '.join(features) or 'none'})"
            )
        if self.loss.center_region != 1.0 and self.model.head.type != "pillar":
            raise ValueError(
                f"loss.center_region ({self.loss.center_region}) applies to the pillar head only, "
                f"not {self.model.head.type!r}; leave it at 1"
            )


def preset_path(name_or_path: str | Path) -> Path:
    """``"synthetic_tiny"`` -> ``configs/synthetic_tiny.yaml``; a path is returned as is."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        return path
    return named_yaml(CONFIG_DIR, name_or_path, "preset", known_as="known presets")


def load_config(preset: str | Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """The defaults, then the preset's overrides (a name in ``configs/`` or a YAML path),
    then the ``"a.b=value"`` strings of ``overrides`` (applied together, so one may depend on
    another). The preset's file name is the default run name. Raises :class:`ConfigError`
    naming the key path of anything wrong."""
    config = Config()
    if preset is not None:
        path = preset_path(preset)
        data = read_yaml(path)
        data.setdefault("name", path.stem)
        config = apply_overrides(config, data)
    if overrides:
        config = apply_overrides(config, merge_overrides(overrides))
    return config


def config_from_dict(data: dict) -> Config:
    """Rebuilds a saved (resolved) config, e.g. from a checkpoint, validating it."""
    return apply_overrides(Config(), data)


def config_to_dict(config: Config) -> dict:
    return to_dict(config)


def save_config(config: Config, path: str | Path) -> None:
    """Writes the resolved config as YAML (every field, so the file alone reproduces it)."""
    Path(path).write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
