"""Reference of ``bilinear_gather``: ``torch.nn.functional.grid_sample``, its stated oracle."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bilinear_gather_reference(
    grid: torch.Tensor, coords: torch.Tensor, batch_index: torch.Tensor, mode: str = "bilinear"
) -> torch.Tensor:
    """Samples ``grid [B, C, H, W]`` at ``coords [N, 2]`` (cell units, column first) of frame
    ``batch_index [N]``. Returns ``[N, C]`` in the grid's dtype.

    Cell (r, c) holds its value at (c + 0.5, r + 0.5), so normalising by W and H gives exactly
    ``grid_sample(..., align_corners=False, padding_mode="zeros")``. Half grids are sampled
    in float32 (the normalised positions of a wide grid do not fit half precision) and the
    result rounded once, as the kernels do; autocast is kept out for the same reason. A
    point with a non-finite coordinate gets NaN in both modes. Every frame samples all
    points and the right frame is selected per point: B times the work, but no
    data-dependent shapes, so it also runs under ``torch.compile(fullgraph=True)``. Only
    ``grid`` receives a gradient.
    """
    b, c, h, w = grid.shape
    n = coords.shape[0]
    if n == 0:
        return grid.new_zeros((0, c))
    work = grid.float() if grid.dtype in (torch.float16, torch.bfloat16) else grid
    coords = coords.detach().to(work.dtype)
    scale = coords.new_tensor([2.0 / w, 2.0 / h])
    norm = (coords * scale - 1.0).view(1, 1, n, 2).expand(b, 1, n, 2)
    with torch.autocast(grid.device.type, enabled=False):
        sampled = F.grid_sample(work, norm, mode=mode, padding_mode="zeros", align_corners=False)
    sampled = sampled.view(b, c, n)  # [B, C, N]
    pick = batch_index.long().view(1, 1, n).expand(1, c, n)
    out = sampled.gather(0, pick).view(c, n).t()
    finite = torch.isfinite(coords).all(dim=1, keepdim=True)
    out = torch.where(finite, out, torch.full_like(out, float("nan")))
    return out.to(grid.dtype)
