"""``bilinear_gather``: pillar -> point sampling of a dense feature grid."""

from __future__ import annotations

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.bilinear_gather import bilinear_gather_reference
from ._checks import FLOAT_DTYPES, INDEX_DTYPES, check_length, check_same_device, check_tensor, validating

MODES = ("bilinear", "nearest")


def bilinear_gather(
    grid: torch.Tensor,
    coords: torch.Tensor,
    batch_index: torch.Tensor | None = None,
    mode: str = "bilinear",
    *,
    check_index: bool = True,
) -> torch.Tensor:
    """Samples a feature grid at continuous positions.

    Args:
        grid: ``[B, C, H, W]`` float features, any memory format (fastest channels-last).
        coords: ``[N, 2]`` float positions in cell units, column (W axis) first: cell
            (r, c) covers [c, c+1) x [r, r+1) and holds its value at (c + 0.5, r + 0.5).
        batch_index: ``[N]`` int64 (int32 accepted) frame of each point, default all 0.
        mode: ``"bilinear"`` (the four surrounding cell centres) or ``"nearest"``.
        check_index: check that ``batch_index`` lies in ``[0, B)`` before launching
            (ValueError). On CUDA this reads two values back to the host, a stall of the
            pipeline: pass False where the frames are known to be valid (the model's own
            calls). Without the check nothing is read out of bounds: the CUDA kernel gives an
            out-of-range frame's points zero features, the CPU kernel refuses them
            (RuntimeError). Skipped under ``torch.compile``.

    Returns:
        ``[N, C]`` in the dtype of ``grid``. Neighbours outside the grid contribute zero. This
        equals ``grid_sample(grid, coords / (W, H) * 2 - 1, mode, padding_mode="zeros",
        align_corners=False)``; nearest rounds half-way positions to even as grid_sample does.
        Half grids are sampled in float32 and rounded once; float64 grids in float64. A point
        with a non-finite coordinate gets NaN features in both modes (grid_sample gives NaN
        for bilinear but 0 for nearest; we do not let a bad position pass silently).

    Gradient: with respect to ``grid`` only; ``coords`` receives none (positions come from
    the points and are not learnt).
    """
    check_tensor("grid", grid, dims=4, dtypes=FLOAT_DTYPES)
    check_tensor("coords", coords, dims=2, dtypes=FLOAT_DTYPES, last=2)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    n = coords.shape[0]
    check_same_device(grid=grid, coords=coords)
    if n > 0 and grid.shape[0] == 0:
        raise ValueError(f"grid must have at least one frame to sample coords from, got shape {tuple(grid.shape)}")
    given = batch_index is not None
    if batch_index is None:
        # All in frame 0, known valid: no check needs to read values back.
        batch_index = torch.zeros(n, dtype=torch.int64, device=coords.device)
    check_tensor("batch_index", batch_index, dims=1, dtypes=INDEX_DTYPES)
    check_length("batch_index", batch_index, n, "coords")
    check_same_device(grid=grid, coords=coords, batch_index=batch_index)
    if given and check_index and validating() and n > 0:
        # Both bounds in one read-back (on CUDA, one host synchronisation).
        low, high = torch.stack(torch.aminmax(batch_index)).tolist()
        if low < 0 or high >= grid.shape[0]:
            raise ValueError(f"batch_index must lie in [0, {grid.shape[0]}) (grid batch), found [{low}, {high}]")
    if coords.dtype in (torch.float16, torch.bfloat16):
        coords = coords.float()  # half precision cannot address a 2560-wide grid exactly
    if use_compiled("bilinear_gather", grid.device):
        return torch.ops.pillar_ext.bilinear_gather(grid, coords, batch_index, mode)
    return bilinear_gather_reference(grid, coords, batch_index.long(), mode)


def grad_is_channels_last(grid: torch.Tensor) -> bool:
    """Whether the gradient of ``grid`` is laid out channels-last: when ``grid`` is, and is not
    also plainly contiguous (as a grid with C == 1 or H == W == 1 is in both formats)."""
    return grid.is_contiguous(memory_format=torch.channels_last) and not grid.is_contiguous()


# Fake kernels (shapes for torch.compile and meta tensors) and autograd of the compiled ops.
if _loader.LOADED:

    @torch.library.register_fake("pillar_ext::bilinear_gather")
    def _bilinear_gather_fake(grid, coords, batch_index, mode):
        return grid.new_empty((coords.shape[0], grid.shape[1]))

    @torch.library.register_fake("pillar_ext::bilinear_gather_backward")
    def _bilinear_gather_backward_fake(grad_out, coords, batch_index, grid_size, mode, channels_last):
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        return grad_out.new_empty(grid_size).contiguous(memory_format=fmt)

    def _bilinear_gather_setup_context(ctx, inputs, output):
        grid, coords, batch_index, mode = inputs
        ctx.save_for_backward(coords, batch_index)
        ctx.grid_size = grid.shape
        ctx.mode = mode
        ctx.channels_last = grad_is_channels_last(grid)

    def _bilinear_gather_backward(ctx, grad_out):
        coords, batch_index = ctx.saved_tensors
        grad_grid = torch.ops.pillar_ext.bilinear_gather_backward(
            grad_out, coords, batch_index, ctx.grid_size, ctx.mode, ctx.channels_last
        )
        return grad_grid, None, None, None

    torch.library.register_autograd(
        "pillar_ext::bilinear_gather",
        _bilinear_gather_backward,
        setup_context=_bilinear_gather_setup_context,
    )
