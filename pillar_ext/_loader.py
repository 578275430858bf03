"""Finds the compiled operator library, or says once why the pure-torch references run.

``import pillar_ext`` never fails because of the compiled library: when ``pillar_ext._C``
is missing, was built against another torch, or ``PILLAR_EXT_FORCE_REFERENCE=1`` is set,
every public function runs its pure-torch reference instead and a single warning says why
and how to build.

Which kernels exist is decided once, at import, into plain dictionaries, so that the
wrappers' dispatch is a constant lookup that ``torch.compile`` traces without graph breaks.
"""

from __future__ import annotations

import importlib
import os
import warnings

import torch

BUILD_HINT = "build it with `pip install --no-build-isolation -e .` in the source tree (with torch already installed)"

# Every op of csrc/ops.cpp, by its name under torch.ops.pillar_ext.
OP_NAMES = (
    "scatter_max",
    "scatter_max_backward",
    "scatter_max_values",
    "scatter_max_winners",
    "scatter_max_winners_backward",
    "bilinear_gather",
    "bilinear_gather_backward",
    "box_iou",
    "nms_rotated",
    "nms_rotated_padded",
    "points_in_boxes",
    "pillar_statistics",
    "batch_norm_relu",
    "batch_norm_relu_backward",
    "batch_norm_relu_cat",
    "batch_norm_relu_cat_backward",
    "batch_norm_add_relu",
    "batch_norm_add_relu_backward",
)


def _torch_base_version(version: str) -> str:
    return version.split("+")[0]


def _load() -> tuple[bool, str, bool]:
    """Returns (loaded, reason if not, built with CUDA)."""
    if os.environ.get("PILLAR_EXT_FORCE_REFERENCE", "").strip() not in ("", "0"):
        return False, "PILLAR_EXT_FORCE_REFERENCE is set", False
    try:
        # Registers torch.ops.pillar_ext.* as a side effect.
        _C = importlib.import_module("pillar_ext._C")
    except (ImportError, OSError) as exc:
        return False, f"the compiled library pillar_ext._C could not be loaded ({exc})", False
    built = getattr(_C, "built_with_torch", "unknown")
    if _torch_base_version(built) != _torch_base_version(torch.__version__):
        return (
            False,
            f"pillar_ext._C was built with torch {built} but torch {torch.__version__} is installed; rebuild it",
            False,
        )
    return True, "", bool(getattr(_C, "with_cuda", 0))


LOADED, NOT_LOADED_REASON, BUILT_WITH_CUDA = _load()
if not LOADED and NOT_LOADED_REASON != "PILLAR_EXT_FORCE_REFERENCE is set":
    warnings.warn(
        f"pillar_ext is running its pure-torch reference ops: {NOT_LOADED_REASON}; {BUILD_HINT}.",
        RuntimeWarning,
        stacklevel=2,
    )


def _has_kernel(op: str, dispatch_key: str) -> bool:
    if not LOADED:
        return False
    try:
        return torch._C._dispatch_has_kernel_for_dispatch_key(f"pillar_ext::{op}", dispatch_key)
    except RuntimeError:  # a library built before the op existed: its reference runs
        return False


# {device type: {op name: has a compiled kernel}}, fixed at import.
KERNELS: dict[str, dict[str, bool]] = {
    "cpu": {op: _has_kernel(op, "CPU") for op in OP_NAMES},
    "cuda": {op: _has_kernel(op, "CUDA") for op in OP_NAMES},
}


def use_compiled(op: str, device: torch.device) -> bool:
    """Whether ``op`` has a compiled kernel for tensors on ``device``."""
    return KERNELS.get(device.type, {}).get(op, False)
