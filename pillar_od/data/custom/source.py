"""The ``data.custom`` config section: a custom-format folder's options and building a split."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ...configtools import field_values
from ..class_map import check_class_map
from ..conventions import check_convention
from .dataset import CustomDataset


@dataclass(frozen=True)
class CustomSource:
    """A folder in the custom format (``docs/custom_data.md``). Splits come from
    ``splits/<split>.txt``; ``class_map`` values are class ids or ``"ignore"``.

    ``bin_columns`` has no default: a ``.bin`` file has no header, so its row width must be
    stated (datasets with ``.bin`` files refuse to build without it). ``point_features``
    name the columns after x, y, z; ``intensity_scale`` is the files' full-scale intensity
    (255 for 8-bit sensors) and ``origin_height`` the frame origin's height above the
    ground in metres (a roof LiDAR's frame: about 1.8): both are converted on load.
    """

    root: str = "data/custom"
    class_map: dict[str, int | str] = field(default_factory=lambda: {"car": 1, "pedestrian": 2, "cyclist": 4})
    point_features: tuple[str, ...] = ("intensity",)
    bin_columns: int | None = None
    intensity_scale: float = 1.0
    origin_height: float = 0.0
    unknown_classes: Literal["error", "drop", "ignore"] = "error"
    drop_nan_points: bool = False
    on_bad_frame: Literal["raise", "skip"] = "raise"

    def validate(self):
        check_class_map(self.class_map, allow_ignore=True)
        check_convention(self.point_features, self.intensity_scale, self.origin_height)
        if self.bin_columns is not None and self.bin_columns < 3 + len(self.point_features):
            raise ValueError(
                f"bin_columns must be >= 3 + len(point_features) = {3 + len(self.point_features)} "
                f"(x, y, z, {', '.join(self.point_features) or 'no features'}), got {self.bin_columns}"
            )

    def build(self, split: str) -> CustomDataset:
        """The frames of ``split``: every field is the :class:`CustomDataset` argument of its name."""
        return CustomDataset(split=split, **field_values(self))
