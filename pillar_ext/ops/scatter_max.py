"""``scatter_max``: point -> pillar pooling by maximum."""

from __future__ import annotations

import torch

from .._loader import use_compiled
from ..reference.scatter_max import scatter_max_reference
from ._checks import FLOAT_DTYPES, INDEX_DTYPES, check_length, check_same_device, check_tensor, validating


def scatter_max(
    src: torch.Tensor, index: torch.Tensor, num_segments: int, *, check_index: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-segment, per-channel maximum.

    Args:
        src: ``[N, C]`` float16, bfloat16, float32 or float64 point features.
        index: ``[N]`` int64 (int32 accepted) segment of each row; a negative index skips the
            row; an index >= ``num_segments`` is an error.
        num_segments: ``S``, the number of output rows (e.g. ``B * H * W`` pillars).
        check_index: check ``index < num_segments`` before launching. On CUDA this reads one
            value back to the host; pass False where the indices are known to be valid (the
            kernels never write out of bounds: they skip such rows). Skipped under
            ``torch.compile``.

    Returns:
        ``out [S, C]`` (dtype of ``src``): the maximum over the rows of each segment, 0 for
        empty segments; ``argmax [S, C]`` int64: the row holding it, -1 for empty segments.
        Ties go to the lowest row index on every device. NaN propagates as in
        ``torch.amax`` (the lowest NaN row is the argmax).

    Gradient: each output gradient flows to its argmax row only; ``index`` gets none.
    """
    check_tensor("src", src, dims=2, dtypes=FLOAT_DTYPES)
    check_tensor("index", index, dims=1, dtypes=INDEX_DTYPES)
    check_length("index", index, src.shape[0], "src")
    check_same_device(src=src, index=index)
    if not isinstance(num_segments, (int, torch.SymInt)) or num_segments < 0:
        raise ValueError(f"num_segments must be a non-negative int, got {num_segments!r}")
    index = index.long()
    if check_index and validating() and index.numel() > 0:
        top = int(index.max())
        if top >= num_segments:
            raise ValueError(f"index must be < num_segments ({num_segments}), found {top}")
    if use_compiled("scatter_max", src.device):
        return torch.ops.pillar_ext.scatter_max(src, index, num_segments)
    return scatter_max_reference(src, index, num_segments)
