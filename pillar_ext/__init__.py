"""pillar_ext: the operator library of pillar-od.

Seven ops, each a C++ (CPU) kernel, a CUDA kernel, a pure-torch reference, a fake kernel for
``torch.compile`` and, where differentiable, autograd:

- :func:`scatter_max`: point -> pillar pooling by maximum (with argmax);
  :func:`scatter_max_values`: the maximum alone (its own schema op; with a gradient, the
  ``scatter_max_winners`` op, whose backward state is ``[N, C]`` bool rather than an
  ``[S, C]`` argmax).
- :func:`bilinear_gather`: pillar -> point sampling (bilinear or nearest).
- :func:`box_iou_bev`, :func:`box_iou_3d`: rotated-box IoU.
- :func:`nms_rotated`, :func:`batched_nms_rotated`: greedy rotated NMS (``padded=True``:
  a static ``[N]`` result, -1 after the kept indices, with no host read-back; its own
  schema op, ``nms_rotated_padded``).
- :func:`points_in_boxes`: which box contains each point.
- :func:`pillar_statistics`: per point, the count, mean and covariance of its pillar
  (point decoration).
- :func:`batch_norm_relu`: training-mode BatchNorm over the rows of ``[N, C]`` then ReLU,
  fused, returning the batch mean and invstd (the per-point MLPs);
  :func:`batch_norm_relu_cat` the same over several inputs' concatenated columns, written
  straight into the concatenation (the view CNNs' upsampled branches);
  :func:`batch_norm_add_relu` with a residual added before the ReLU (a basic block's second
  norm and shortcut).

Boxes are ``(x, y, z, l, w, h, heading)``: geometric centre, length along the heading, heading
in radians counter-clockwise about +z from +x. When the compiled library is missing, the
references run instead (see :func:`has_compiled_ops`).
"""

from . import _loader
from .ops.batch_norm_relu import batch_norm_add_relu, batch_norm_relu, batch_norm_relu_cat
from .ops.bilinear_gather import bilinear_gather
from .ops.box_iou import box_iou_3d, box_iou_bev
from .ops.nms_rotated import batched_nms_rotated, nms_rotated
from .ops.pillar_statistics import pillar_statistics
from .ops.points_in_boxes import points_in_boxes
from .ops.scatter_max import scatter_max, scatter_max_values


def has_compiled_ops() -> bool:
    """True when the compiled library is loaded (CPU kernels, and CUDA kernels if built with
    CUDA); False when the pure-torch references run, e.g. with PILLAR_EXT_FORCE_REFERENCE=1."""
    return _loader.LOADED


def compiled_ops_status() -> str:
    """One line saying which implementation runs and why."""
    if not _loader.LOADED:
        return f"pure-torch references ({_loader.NOT_LOADED_REASON})"
    return "compiled kernels (CPU" + (" + CUDA)" if _loader.BUILT_WITH_CUDA else ")")


__all__ = [
    "batch_norm_add_relu",
    "batch_norm_relu",
    "batch_norm_relu_cat",
    "batched_nms_rotated",
    "bilinear_gather",
    "box_iou_3d",
    "box_iou_bev",
    "compiled_ops_status",
    "has_compiled_ops",
    "nms_rotated",
    "pillar_statistics",
    "points_in_boxes",
    "scatter_max",
    "scatter_max_values",
]
