"""References of ``scatter_max``, ``scatter_max_values`` and ``scatter_max_winners`` built from
``torch.scatter_reduce``."""

from __future__ import annotations

import torch


def scatter_max_reference(
    src: torch.Tensor, index: torch.Tensor, num_segments: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-segment, per-channel maximum of ``src [N, C]`` over rows grouped by ``index [N]``.

    Returns ``out [num_segments, C]`` (0 for empty segments) and ``argmax [num_segments, C]``
    int64 (the lowest row index reaching the maximum, -1 for empty segments). Rows with a
    negative index, or one >= ``num_segments``, are skipped (as in the kernels). NaN propagates as in ``torch.amax``: a NaN in a segment makes
    that channel NaN, and the lowest NaN row is its argmax. The gradient of ``out`` flows to
    the argmax rows only, because ``out`` is gathered from ``src`` at ``argmax``.
    """
    n, c = src.shape
    if n == 0:  # nothing to gather from: every segment is empty
        # Zeros that are still a function of src (an empty sum), as the kernels' output is
        # to autograd: a backward through them runs, and gives src its empty gradient.
        out = src.sum(0, keepdim=True).expand(num_segments, c).clone()
        return out, torch.full((num_segments, c), -1, dtype=torch.int64, device=src.device)
    index = index.long()
    valid = (index >= 0) & (index < num_segments)
    seg = torch.where(valid, index, torch.full_like(index, num_segments))  # parking segment
    seg2d = seg.unsqueeze(1).expand(n, c)
    big = torch.iinfo(torch.int64).max
    with torch.no_grad():
        peak = torch.full((num_segments + 1, c), float("-inf"), dtype=src.dtype, device=src.device)
        peak = peak.scatter_reduce(0, seg2d, src, "amax", include_self=True)
        # NaN wins a segment if any of its rows is NaN; amax propagates NaN on every backend,
        # but make it explicit rather than rely on it.
        has_nan = torch.zeros((num_segments + 1, c), dtype=torch.float32, device=src.device)
        has_nan = has_nan.scatter_reduce(0, seg2d, src.isnan().float(), "amax", include_self=True) > 0
        peak = torch.where(has_nan, torch.full_like(peak, float("nan")), peak)
        at_peak = peak.gather(0, seg2d)
        wins = (src == at_peak) | (src.isnan() & at_peak.isnan())
        rows = torch.arange(n, device=src.device).unsqueeze(1).expand(n, c)
        candidates = torch.where(wins, rows, torch.full_like(rows, big))
        argmax = torch.full((num_segments + 1, c), big, dtype=torch.int64, device=src.device)
        argmax = argmax.scatter_reduce(0, seg2d, candidates, "amin", include_self=True)
        argmax = argmax[:num_segments]
        argmax = torch.where(argmax == big, torch.full_like(argmax, -1), argmax)
    filled = argmax >= 0
    cols = torch.arange(c, device=src.device).unsqueeze(0).expand_as(argmax)
    out = src[argmax.clamp(min=0), cols]
    out = torch.where(filled, out, torch.zeros_like(out))
    return out, argmax


def scatter_max_values_reference(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    """``out [num_segments, C]`` of :func:`scatter_max_reference` (values only, no gradient
    needed: the ``scatter_max_values`` op's reference)."""
    with torch.no_grad():
        return scatter_max_reference(src, index, num_segments)[0]


def scatter_max_winners_reference(
    src: torch.Tensor, index: torch.Tensor, num_segments: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``out [num_segments, C]`` of :func:`scatter_max_reference` and ``winners [N, C]`` bool:
    ``winners[i, c]`` is True where row ``i`` is the argmax of its segment for channel ``c``
    (so at most one row per segment and channel; all False for skipped rows). Not
    differentiable itself: the ``scatter_max_winners`` op's reference."""
    n, c = src.shape
    with torch.no_grad():
        out, argmax = scatter_max_reference(src, index, num_segments)
        winners = torch.zeros(n * c, dtype=torch.bool, device=src.device)
        cols = torch.arange(c, device=src.device).unsqueeze(0)
        winners[(argmax * c + cols)[argmax >= 0]] = True
    return out, winners.view(n, c)


def scatter_max_winners_backward_reference(
    grad_out: torch.Tensor, winners: torch.Tensor, index: torch.Tensor
) -> torch.Tensor:
    """``grad_src [N, C]``: ``grad_out[index[i], c]`` where ``winners[i, c]``, else 0 (and 0
    for rows whose index is negative or >= ``grad_out.shape[0]``)."""
    segments = grad_out.shape[0]
    index = index.long()
    valid = (index >= 0) & (index < segments)
    if segments == 0:  # nothing to read: every row is skipped
        return grad_out.new_zeros((index.shape[0], grad_out.shape[1]))
    upstream = grad_out.index_select(0, index.clamp(0, segments - 1))
    keep = winners & valid.unsqueeze(1)
    return torch.where(keep, upstream, torch.zeros_like(upstream))
