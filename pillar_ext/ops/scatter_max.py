"""``scatter_max``: point -> pillar pooling by maximum; ``scatter_max_values``: the same
maximum without its argmax (differentiable through the ``scatter_max_winners`` op)."""

from __future__ import annotations

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.scatter_max import scatter_max_reference, scatter_max_values_reference
from ._checks import FLOAT_DTYPES, INDEX_DTYPES, check_length, check_same_device, check_tensor, validating


def scatter_max(
    src: torch.Tensor, index: torch.Tensor, num_segments: int, *, check_index: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-segment, per-channel maximum.

    Args:
        src: ``[N, C]`` float16, bfloat16, float32 or float64 point features.
        index: ``[N]`` int64 (int32 accepted) segment of each row; a negative index skips the
            row; an index >= ``num_segments`` is an error (ValueError) with ``check_index``,
            and a skipped row without it.
        num_segments: ``S``, the number of output rows (e.g. ``B * H * W`` pillars).
        check_index: check ``index < num_segments`` before launching. On CUDA this reads one
            value back to the host; pass False where the indices are known to be valid. With
            False, a row whose index is >= ``num_segments`` is skipped like a negative one
            (no output, no gradient), on every device and in the reference: nothing is
            written out of bounds. Skipped under ``torch.compile``.

    Returns:
        ``out [S, C]`` (dtype of ``src``): the maximum over the rows of each segment, 0 for
        empty segments; ``argmax [S, C]`` int64: the row holding it, -1 for empty segments.
        Ties go to the lowest row index on every device. NaN propagates as in
        ``torch.amax`` (the lowest NaN row is the argmax).

    Gradient: each output gradient flows to its argmax row only; ``index`` gets none.
    """
    _check_arguments(src, index, num_segments, check_index)
    if use_compiled("scatter_max", src.device):
        # The kernels take int32 and int64 indices as they are.
        return torch.ops.pillar_ext.scatter_max(src, index, num_segments)
    return scatter_max_reference(src, index.long(), num_segments)


def scatter_max_values(
    src: torch.Tensor, index: torch.Tensor, num_segments: int, *, check_index: bool = True
) -> torch.Tensor:
    """``scatter_max(src, index, num_segments)[0]`` without the argmax ``[S, C]``.

    Arguments, the output ``[S, C]`` (dtype of ``src``) and its NaN, tie and empty-segment
    rules as in :func:`scatter_max`; on each device the values are the ones
    :func:`scatter_max` gives there (bit for bit, except a NaN's payload).

    Gradient: as :func:`scatter_max`'s. Each output gradient flows to the row holding the
    maximum (the lowest row among ties, the lowest NaN row) and nowhere else; skipped rows
    and ``index`` get none.

    Cost: without a gradient (``src`` needs none, or grad mode is off) nothing beside the
    output is kept: on CUDA the output is its own accumulator (no 64-bit key buffer over
    every segment and channel, no decode pass); on the CPU the argmax writes go. With one,
    the backward's state is ``winners [N, C]`` bool (the ``scatter_max_winners`` op: whether
    each row holds its segment's maximum), one byte per point and channel instead of
    :func:`scatter_max`'s int64 argmax at every segment and channel, and the backward reads
    it beside its own ``[N, C]`` output. For a canvas (most segments empty, N below S) that is
    the cheaper gradient: at batch 8 on 512 x 512, 150 MB against 2.1 GB at C = 128. Where
    the argmax itself is wanted, use :func:`scatter_max`.
    """
    _check_arguments(src, index, num_segments, check_index)
    if src.requires_grad and torch.is_grad_enabled():
        # The winners op records the backward; the winners are autograd's saved state only.
        if use_compiled("scatter_max_winners", src.device):
            return torch.ops.pillar_ext.scatter_max_winners(src, index, num_segments)[0]
        return scatter_max_reference(src, index.long(), num_segments)[0]  # gathers: differentiable
    if use_compiled("scatter_max_values", src.device):
        return torch.ops.pillar_ext.scatter_max_values(src, index, num_segments)
    return scatter_max_values_reference(src, index.long(), num_segments)


def _check_arguments(src: torch.Tensor, index: torch.Tensor, num_segments: int, check_index: bool) -> None:
    """The checks both functions make (ValueError naming the argument)."""
    check_tensor("src", src, dims=2, dtypes=FLOAT_DTYPES)
    check_tensor("index", index, dims=1, dtypes=INDEX_DTYPES)
    check_length("index", index, src.shape[0], "src")
    check_same_device(src=src, index=index)
    if not isinstance(num_segments, (int, torch.SymInt)) or num_segments < 0:
        raise ValueError(f"num_segments must be a non-negative int, got {num_segments!r}")
    if check_index and validating() and index.numel() > 0:
        top = int(index.max())
        if top >= num_segments:
            raise ValueError(f"index must be < num_segments ({num_segments}), found {top}")


# Fake kernels (shapes for torch.compile and meta tensors) and autograd of the compiled ops.
if _loader.LOADED:

    @torch.library.register_fake("pillar_ext::scatter_max")
    def _scatter_max_fake(src, index, num_segments):
        shape = (num_segments, src.shape[1])
        return src.new_empty(shape), src.new_empty(shape, dtype=torch.int64)

    @torch.library.register_fake("pillar_ext::scatter_max_backward")
    def _scatter_max_backward_fake(grad_out, argmax, index):
        return grad_out.new_empty((index.shape[0], grad_out.shape[1]))

    def _scatter_max_setup_context(ctx, inputs, output):
        _, index, _ = inputs
        _, argmax = output
        ctx.save_for_backward(index, argmax)
        # argmax is an integer output and takes no gradient, but autograd would still hand
        # the backward a zero tensor for it: an int64 fill of segments x channels, 8 bytes at
        # every cell and channel of a canvas, for each of a training step's three scatters.
        # Unmaterialised, it stays None.
        ctx.set_materialize_grads(False)

    def _scatter_max_backward(ctx, grad_out, grad_argmax):
        if grad_out is None:  # the values took no gradient either
            return None, None, None
        index, argmax = ctx.saved_tensors
        grad_src = torch.ops.pillar_ext.scatter_max_backward(grad_out, argmax, index)
        return grad_src, None, None

    torch.library.register_autograd(
        "pillar_ext::scatter_max", _scatter_max_backward, setup_context=_scatter_max_setup_context
    )


# A library built before the values-only op existed runs its reference instead.
if _loader.LOADED and hasattr(torch.ops.pillar_ext, "scatter_max_values"):

    @torch.library.register_fake("pillar_ext::scatter_max_values")
    def _scatter_max_values_fake(src, index, num_segments):
        return src.new_empty((num_segments, src.shape[1]))


# Likewise the winners ops: without them a gradient goes through the reference.
if _loader.LOADED and hasattr(torch.ops.pillar_ext, "scatter_max_winners"):

    @torch.library.register_fake("pillar_ext::scatter_max_winners")
    def _scatter_max_winners_fake(src, index, num_segments):
        return src.new_empty((num_segments, src.shape[1])), src.new_empty(src.shape, dtype=torch.bool)

    @torch.library.register_fake("pillar_ext::scatter_max_winners_backward")
    def _scatter_max_winners_backward_fake(grad_out, winners, index):
        return grad_out.new_empty((index.shape[0], grad_out.shape[1]))

    def _scatter_max_winners_setup_context(ctx, inputs, output):
        _, index, _ = inputs
        _, winners = output
        ctx.save_for_backward(index, winners)
        # As for scatter_max: no zero tensor for the winners' (never used) gradient.
        ctx.set_materialize_grads(False)

    def _scatter_max_winners_backward(ctx, grad_out, grad_winners):
        if grad_out is None:
            return None, None, None
        index, winners = ctx.saved_tensors
        grad_src = torch.ops.pillar_ext.scatter_max_winners_backward(grad_out, winners, index)
        return grad_src, None, None

    torch.library.register_autograd(
        "pillar_ext::scatter_max_winners",
        _scatter_max_winners_backward,
        setup_context=_scatter_max_winners_setup_context,
    )
