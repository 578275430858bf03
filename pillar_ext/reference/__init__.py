"""Pure-torch references of every pillar_ext op.

Each is the test oracle of its compiled kernels and the fallback when the compiled library
is missing. They favour clarity and exactness (float64 geometry) over speed, run on any
device torch supports, and are differentiable through torch's own autograd where the op is.
They assume validated arguments: the public wrappers in ``pillar_ext.ops`` check first.
"""

from .batch_norm_relu import batch_norm_relu_backward_reference, batch_norm_relu_reference
from .bilinear_gather import bilinear_gather_reference
from .box_iou import box_iou_reference
from .nms_rotated import nms_rotated_reference
from .pillar_statistics import pillar_statistics_reference
from .points_in_boxes import points_in_boxes_reference
from .scatter_max import (
    scatter_max_reference,
    scatter_max_values_reference,
    scatter_max_winners_backward_reference,
    scatter_max_winners_reference,
)

__all__ = [
    "batch_norm_relu_backward_reference",
    "batch_norm_relu_reference",
    "bilinear_gather_reference",
    "box_iou_reference",
    "nms_rotated_reference",
    "pillar_statistics_reference",
    "points_in_boxes_reference",
    "scatter_max_reference",
    "scatter_max_values_reference",
    "scatter_max_winners_backward_reference",
    "scatter_max_winners_reference",
]
