"""``batch_norm_relu``: training-mode BatchNorm over the rows of ``[N, C]``, then ReLU, fused
(the Linear -> BatchNorm1d -> ReLU of the per-point MLPs)."""

from __future__ import annotations

import math

import torch

from .. import _loader
from .._loader import use_compiled
from ..reference.batch_norm_relu import accumulation_dtype, batch_norm_relu_reference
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
    acc = accumulation_dtype(input.dtype)
    allowed = (torch.float64, torch.float32) if acc == torch.float64 else (torch.float32,)
    channels = input.shape[1]
    for name, value in (("weight", weight), ("bias", bias)):
        check_tensor(name, value, dims=1, dtypes=allowed)
        if value.shape[0] != channels:
            raise ValueError(
                f"{name} must have shape [C] = [{channels}] (the columns of input), got {tuple(value.shape)}"
            )
    check_same_device(input=input, weight=weight, bias=bias)
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not math.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a finite float >= 0, got {eps!r}")
    eps = float(eps)
    weight = weight.to(acc)  # no-op unless float32 with float64 input
    bias = bias.to(acc)
    input = input.contiguous()
    if use_compiled("batch_norm_relu", input.device):
        return torch.ops.pillar_ext.batch_norm_relu(input, weight, bias, eps)
    return batch_norm_relu_reference(input, weight, bias, eps)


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
