"""``batch_norm_relu``: training-mode BatchNorm over the rows of ``[N, C]``, then ReLU, fused
(the Linear -> BatchNorm1d -> ReLU of the per-point MLPs); ``batch_norm_relu_cat`` (several
inputs normalised into their concatenation) and ``batch_norm_add_relu`` (a residual added
before the ReLU: a basic block's second norm)."""

from __future__ import annotations

import math

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.batch_norm_relu import (
    accumulation_dtype,
    batch_norm_add_relu_reference,
    batch_norm_relu_cat_reference,
    batch_norm_relu_reference,
)
from ._checks import FLOAT_DTYPES, check_same_device, check_tensor


def batch_norm_relu(
    input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``relu(batch_norm(input, weight, bias, training=True, eps=eps))`` in one op, with the
    batch statistics.

    Equal, up to rounding, to
    ``torch.relu(F.batch_norm(input, None, None, weight, bias, training=True, eps=eps))``;
    no running statistics are read or updated (the caller keeps them, e.g. from ``mean``
    and ``invstd``).

    Args:
        input: ``[N, C]`` float16, bfloat16, float32 or float64, N >= 2 (training statistics
            need at least 2 rows, as torch's BatchNorm refuses 1 value per channel). Made
            contiguous first if it is not (a copy); a contiguous input whose storage offset
            leaves its rows unaligned to 16 bytes is used as it is, through the CUDA kernels'
            scalar path.
        weight: ``[C]`` per-channel scale gamma, in the accumulation dtype: float32 for
            float16 / bfloat16 / float32 input, float64 for float64 input. A float32 weight
            with float64 input is accepted and cast to float64 (its gradient flows back
            through the cast and arrives in float32).
        bias: ``[C]`` per-channel shift beta, the same dtype rules as ``weight``.
        eps: added to the variance, a finite float >= 0. > 0 is recommended: eps == 0 is
            allowed (torch's F.batch_norm refuses it in training), and then a constant
            channel has invstd = inf and a NaN output.

    Returns:
        ``(out, mean, invstd)``:

        - ``out [N, C]`` in input's dtype: relu((input - mean) * invstd * weight + bias),
          computed in the accumulation dtype and rounded once;
        - ``mean [C]``: the per-channel mean over the rows;
        - ``invstd [C]``: 1 / sqrt(biased variance + eps) (the variance divides by N, as
          BatchNorm normalises; the unbiased running-variance update would use N / (N - 1)).

        ``mean`` and ``invstd`` are in the accumulation dtype. The variance is numerically
        robust (Welford per thread / chunk and Chan's merge of the partials, in double
        where they are merged), never E[x^2] - E[x]^2. C == 0 gives empty outputs of these
        shapes. NaN or inf in a channel makes that channel's statistics and output NaN, as
        in torch; other channels are unaffected.

    Gradient: ``out`` is differentiable for input, weight and bias (the ReLU mask is
    recomputed from input and the statistics in the backward, not saved). ``mean`` and
    ``invstd`` are outputs without gradient (non-differentiable; their incoming gradients
    are ignored). Not differentiable twice (the backward is an op without a gradient of its
    own). CPU results are deterministic; CUDA results are deterministic too (no atomics)
    and agree with the CPU to rounding.

    Raises:
        ValueError: naming the argument and what was expected, for an input that is not a
            2-D floating tensor, N < 2, a weight or bias that is not ``[C]`` of the
            accumulation dtype (float32 also allowed with float64 input), tensors on
            different devices, or an eps that is not a finite number >= 0.
    """
    check_tensor("input", input, dims=2, dtypes=FLOAT_DTYPES)
    if input.shape[0] < 2:
        raise ValueError(
            "input: training statistics need at least 2 rows (as torch's BatchNorm refuses 1 value "
            f"per channel), got shape {tuple(input.shape)}"
        )
    weight, bias, eps = _checked_parameters(input, weight, bias, eps, input.shape[1], "the columns of input")
    input = input.contiguous()
    if use_compiled("batch_norm_relu", input.device):
        return torch.ops.pillar_ext.batch_norm_relu(input, weight, bias, eps)
    return batch_norm_relu_reference(input, weight, bias, eps)


def _checked_parameters(
    like: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float, channels: int, columns: str
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """``weight`` and ``bias`` checked against ``channels`` (``columns`` says which) and cast
    to the accumulation dtype of ``like`` (the input); ``eps`` checked, as a float."""
    acc = accumulation_dtype(like.dtype)
    allowed = (torch.float64, torch.float32) if acc == torch.float64 else (torch.float32,)
    for name, value in (("weight", weight), ("bias", bias)):
        check_tensor(name, value, dims=1, dtypes=allowed)
        if value.shape[0] != channels:
            raise ValueError(f"{name} must have shape [C] = [{channels}] ({columns}), got {tuple(value.shape)}")
    check_same_device(input=like, weight=weight, bias=bias)
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not math.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a finite float >= 0, got {eps!r}")
    # The casts are no-ops unless float32 with float64 input.
    return weight.to(acc), bias.to(acc), float(eps)


def batch_norm_relu_cat(
    inputs: list[torch.Tensor] | tuple[torch.Tensor, ...],
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`batch_norm_relu` of ``torch.cat(inputs, dim=1)``, without making that
    concatenation: each input's columns are normalised on their own (as batch norm does any
    column) and written straight into their place in ``out``.

    For a layer that concatenates several branches, each through its own BatchNorm + ReLU,
    and multiplies the result by one matrix (the view CNNs' upsampled stages before the
    fusion's first layer): one ``[N, sum C_i]`` matrix product then replaces a product per
    branch and the sums of their results, forward and backward.

    Args:
        inputs: one or more ``[N, C_i]`` tensors of one floating dtype, one N >= 2 and one
            device (each made contiguous first if it is not).
        weight, bias: ``[sum C_i]``, the branches' parameters concatenated in input order;
            dtype rules as :func:`batch_norm_relu`.
        eps: as :func:`batch_norm_relu`.

    Returns:
        ``(out [N, sum C_i], mean [sum C_i], invstd [sum C_i])``, equal to
        ``batch_norm_relu(torch.cat(inputs, 1), weight, bias, eps)`` (the same kernels per
        segment, so the same roundings). ``out`` is differentiable for every input, weight
        and bias; each input's gradient is its own contiguous ``[N, C_i]``.

    Raises:
        ValueError: for an empty list, an input that is not a 2-D floating tensor, inputs
            that differ in N, dtype or device, and the cases of :func:`batch_norm_relu`.
    """
    if isinstance(inputs, torch.Tensor) or not isinstance(inputs, (list, tuple)) or not inputs:
        raise ValueError("inputs must be a non-empty list of [N, C_i] tensors")
    first = inputs[0]
    for i, value in enumerate(inputs):
        check_tensor(f"inputs[{i}]", value, dims=2, dtypes=FLOAT_DTYPES)
        if value.shape[0] != first.shape[0] or value.dtype != first.dtype:
            raise ValueError(
                f"inputs[{i}] must have the rows and dtype of inputs[0] ({first.shape[0]}, {first.dtype}), "
                f"got shape {tuple(value.shape)} and {value.dtype}"
            )
        check_same_device(**{"inputs[0]": first, f"inputs[{i}]": value})
    if first.shape[0] < 2:
        raise ValueError(
            "inputs: training statistics need at least 2 rows (as torch's BatchNorm refuses 1 value "
            f"per channel), got {first.shape[0]}"
        )
    total = sum(value.shape[1] for value in inputs)
    weight, bias, eps = _checked_parameters(first, weight, bias, eps, total, "the summed columns of inputs")
    inputs = [value.contiguous() for value in inputs]
    if use_compiled("batch_norm_relu_cat", first.device):
        return torch.ops.pillar_ext.batch_norm_relu_cat(inputs, weight, bias, eps)
    return batch_norm_relu_cat_reference(inputs, weight, bias, eps)


def batch_norm_add_relu(
    input: torch.Tensor, residual: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``relu(batch_norm(input, weight, bias, training=True, eps=eps) + residual)`` in one op,
    with the batch statistics of ``input``: a residual block's second batch norm, its
    shortcut sum and its ReLU (:class:`pillar_od.model.view_net.BasicBlock`).

    Args:
        input: as :func:`batch_norm_relu`.
        residual: ``[N, C]``, input's dtype and device (the shortcut); made contiguous first
            if it is not.
        weight, bias, eps: as :func:`batch_norm_relu`.

    Returns:
        ``(out, mean, invstd)``: ``out [N, C]`` in input's dtype,
        ``relu((input - mean) * invstd * weight + bias + residual)`` computed in the
        accumulation dtype and rounded once; ``mean`` and ``invstd`` as
        :func:`batch_norm_relu` (of ``input`` alone; the residual is not normalised).

    Gradient: ``out`` is differentiable for input, residual, weight and bias. The ReLU mask
    is ``out > 0``, read from the saved output as torch's ReLU backward reads its result
    (no extra memory where the next layer keeps that output for its own backward anyway),
    and the residual's gradient is ``grad_out`` under that mask. Not differentiable twice.
    Deterministic on either backend.

    Raises:
        ValueError: the cases of :func:`batch_norm_relu`, and a residual that is not a
            tensor of input's shape, dtype and device.
    """
    check_tensor("input", input, dims=2, dtypes=FLOAT_DTYPES)
    if input.shape[0] < 2:
        raise ValueError(
            "input: training statistics need at least 2 rows (as torch's BatchNorm refuses 1 value "
            f"per channel), got shape {tuple(input.shape)}"
        )
    check_tensor("residual", residual, dims=2, dtypes=(input.dtype,))
    if residual.shape != input.shape:
        raise ValueError(f"residual must have the shape of input {tuple(input.shape)}, got {tuple(residual.shape)}")
    check_same_device(input=input, residual=residual)
    weight, bias, eps = _checked_parameters(input, weight, bias, eps, input.shape[1], "the columns of input")
    input, residual = input.contiguous(), residual.contiguous()
    if use_compiled("batch_norm_add_relu", input.device):
        return torch.ops.pillar_ext.batch_norm_add_relu(input, residual, weight, bias, eps)
    return batch_norm_add_relu_reference(input, residual, weight, bias, eps)


# Fake kernels (shapes for torch.compile and meta tensors) and autograd of the compiled op.
# A library built before the op existed runs its reference instead.
if _loader.LOADED and hasattr(torch.ops.pillar_ext, "batch_norm_relu"):

    @torch.library.register_fake("pillar_ext::batch_norm_relu")
    def _batch_norm_relu_fake(input, weight, bias, eps):
        acc = accumulation_dtype(input.dtype)
        channels = input.shape[1]
        return (
            input.new_empty(input.shape),
            input.new_empty((channels,), dtype=acc),
            input.new_empty((channels,), dtype=acc),
        )

    @torch.library.register_fake("pillar_ext::batch_norm_relu_backward")
    def _batch_norm_relu_backward_fake(grad_out, input, weight, bias, mean, invstd):
        channels = input.shape[1]
        return input.new_empty(input.shape), mean.new_empty((channels,)), mean.new_empty((channels,))

    def _batch_norm_relu_setup_context(ctx, inputs, output):
        input, weight, bias, _ = inputs
        _, mean, invstd = output
        ctx.save_for_backward(input, weight, bias, mean, invstd)
        # The statistics are outputs without gradient: autograd neither asks for nor
        # materialises theirs (a None arrives for each).
        ctx.mark_non_differentiable(mean, invstd)
        ctx.set_materialize_grads(False)

    def _batch_norm_relu_backward(ctx, grad_out, _grad_mean, _grad_invstd):
        if grad_out is None:  # out took no gradient: nothing flows back
            return None, None, None, None
        input, weight, bias, mean, invstd = ctx.saved_tensors
        grad_input, grad_weight, grad_bias = torch.ops.pillar_ext.batch_norm_relu_backward(
            grad_out.contiguous(), input, weight, bias, mean, invstd
        )
        needs = ctx.needs_input_grad
        return (
            grad_input if needs[0] else None,
            grad_weight if needs[1] else None,
            grad_bias if needs[2] else None,
            None,
        )

    torch.library.register_autograd(
        "pillar_ext::batch_norm_relu", _batch_norm_relu_backward, setup_context=_batch_norm_relu_setup_context
    )


if _loader.LOADED and hasattr(torch.ops.pillar_ext, "batch_norm_relu_cat"):

    @torch.library.register_fake("pillar_ext::batch_norm_relu_cat")
    def _batch_norm_relu_cat_fake(inputs, weight, bias, eps):
        first = inputs[0]
        acc = accumulation_dtype(first.dtype)
        total = sum(value.shape[1] for value in inputs)
        return (
            first.new_empty((first.shape[0], total)),
            first.new_empty((total,), dtype=acc),
            first.new_empty((total,), dtype=acc),
        )

    @torch.library.register_fake("pillar_ext::batch_norm_relu_cat_backward")
    def _batch_norm_relu_cat_backward_fake(grad_out, inputs, weight, bias, mean, invstd):
        total = mean.shape[0]
        return [value.new_empty(value.shape) for value in inputs], mean.new_empty((total,)), mean.new_empty((total,))

    def _batch_norm_relu_cat_setup_context(ctx, inputs, output):
        tensors, weight, bias, _ = inputs
        _, mean, invstd = output
        ctx.count = len(tensors)
        ctx.save_for_backward(*tensors, weight, bias, mean, invstd)
        ctx.mark_non_differentiable(mean, invstd)
        ctx.set_materialize_grads(False)

    def _batch_norm_relu_cat_backward(ctx, grad_out, _grad_mean, _grad_invstd):
        if grad_out is None:  # out took no gradient: nothing flows back
            return [None] * ctx.count, None, None, None
        saved = ctx.saved_tensors
        tensors, (weight, bias, mean, invstd) = list(saved[: ctx.count]), saved[ctx.count :]
        grad_inputs, grad_weight, grad_bias = torch.ops.pillar_ext.batch_norm_relu_cat_backward(
            grad_out.contiguous(), tensors, weight, bias, mean, invstd
        )
        needs = ctx.needs_input_grad
        # needs[0] holds one flag per input of the list.
        return (
            [grad if need else None for grad, need in zip(grad_inputs, needs[0])],
            grad_weight if needs[1] else None,
            grad_bias if needs[2] else None,
            None,
        )

    torch.library.register_autograd(
        "pillar_ext::batch_norm_relu_cat",
        _batch_norm_relu_cat_backward,
        setup_context=_batch_norm_relu_cat_setup_context,
    )


if _loader.LOADED and hasattr(torch.ops.pillar_ext, "batch_norm_add_relu"):

    @torch.library.register_fake("pillar_ext::batch_norm_add_relu")
    def _batch_norm_add_relu_fake(input, residual, weight, bias, eps):
        acc = accumulation_dtype(input.dtype)
        channels = input.shape[1]
        return (
            input.new_empty(input.shape),
            input.new_empty((channels,), dtype=acc),
            input.new_empty((channels,), dtype=acc),
        )

    @torch.library.register_fake("pillar_ext::batch_norm_add_relu_backward")
    def _batch_norm_add_relu_backward_fake(grad_out, out, input, weight, bias, mean, invstd):
        channels = input.shape[1]
        return (
            input.new_empty(input.shape),
            input.new_empty(input.shape),
            mean.new_empty((channels,)),
            mean.new_empty((channels,)),
        )

    def _batch_norm_add_relu_setup_context(ctx, inputs, output):
        input, _, weight, bias, _ = inputs
        out, mean, invstd = output
        # out, not the residual: the mask is out > 0 (and the next layer keeps out anyway).
        ctx.save_for_backward(out, input, weight, bias, mean, invstd)
        ctx.mark_non_differentiable(mean, invstd)
        ctx.set_materialize_grads(False)

    def _batch_norm_add_relu_backward(ctx, grad_out, _grad_mean, _grad_invstd):
        if grad_out is None:  # out took no gradient: nothing flows back
            return None, None, None, None, None
        out, input, weight, bias, mean, invstd = ctx.saved_tensors
        grad_input, grad_residual, grad_weight, grad_bias = torch.ops.pillar_ext.batch_norm_add_relu_backward(
            grad_out.contiguous(), out, input, weight, bias, mean, invstd
        )
        needs = ctx.needs_input_grad
        return (
            grad_input if needs[0] else None,
            grad_residual if needs[1] else None,
            grad_weight if needs[2] else None,
            grad_bias if needs[3] else None,
            None,
        )

    torch.library.register_autograd(
        "pillar_ext::batch_norm_add_relu",
        _batch_norm_add_relu_backward,
        setup_context=_batch_norm_add_relu_setup_context,
    )
