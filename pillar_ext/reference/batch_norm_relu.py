"""References of ``batch_norm_relu``, ``batch_norm_relu_cat`` and ``batch_norm_add_relu``
and their backwards, in plain torch."""

from __future__ import annotations

import torch


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 for float64 input, float32 for float16 / bfloat16 / float32 input."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def batch_norm_relu_reference(
    input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training-mode BatchNorm over the rows of ``input [N, C]``, then ReLU.

    ``weight`` and ``bias`` are ``[C]`` in the accumulation dtype (see
    :func:`accumulation_dtype`), as are the returned ``mean`` and
    ``invstd = 1 / sqrt(biased variance + eps)``; ``out [N, C]`` is in input's dtype,
    computed in the accumulation dtype and rounded once. The variance is the two-pass one,
    about the mean (no E[x^2] - E[x]^2 cancellation). The pre-activation is rounded as the
    kernels round it, ``(x - mean) * (weight * invstd) + bias`` one operation at a time, so
    that the ReLU mask matches theirs given the same statistics.

    ``out`` is differentiable through torch's autograd (for input, weight and bias, also
    through the statistics); ``mean`` and ``invstd`` are returned detached, as the op
    defines them without a gradient.
    """
    pre, mean, invstd = _training_batch_norm(input, weight, bias, eps)
    return torch.relu(pre).to(input.dtype), mean, invstd


def _training_batch_norm(
    input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(pre, mean, invstd)``: the batch norm of ``input [N, C]``'s rows in the accumulation
    dtype, rounded as the kernels round it, and its statistics (detached)."""
    x = input.to(accumulation_dtype(input.dtype))
    mean = x.mean(dim=0)
    centred = x - mean
    var = centred.square().mean(dim=0)
    invstd = 1.0 / torch.sqrt(var + eps)
    pre = centred * (weight * invstd) + bias
    return pre, mean.detach(), invstd.detach()


def batch_norm_relu_backward_reference(
    grad_out: torch.Tensor,
    input: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    mean: torch.Tensor,
    invstd: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of ``batch_norm_relu``'s ``out`` for input, weight and bias, given the
    forward's ``mean`` and ``invstd``: the formula the kernels implement.

    With g = grad_out where the recomputed pre-activation is > 0 (else 0) and
    xhat = (x - mean) * invstd, all in the accumulation dtype::

        grad_bias   = sum over rows of g
        grad_weight = sum over rows of g * xhat
        grad_input  = weight * invstd * (g - grad_bias / N - xhat * grad_weight / N)

    Returns ``(grad_input [N, C] in input's dtype, grad_weight [C], grad_bias [C])``.
    """
    acc = mean.dtype
    g_out = grad_out.to(acc)
    pre = (input.to(acc) - mean) * (weight * invstd) + bias
    g = torch.where(pre > 0, g_out, torch.zeros_like(g_out))
    return _batch_norm_backward(g, input, weight, mean, invstd)


def _batch_norm_backward(
    g: torch.Tensor, input: torch.Tensor, weight: torch.Tensor, mean: torch.Tensor, invstd: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(grad_input, grad_weight, grad_bias)`` of a training batch norm given the gradient
    ``g [N, C]`` (accumulation dtype) at its output, after the ReLU's mask."""
    x = input.to(mean.dtype)
    n = x.shape[0]
    xhat = (x - mean) * invstd
    grad_bias = g.sum(dim=0)
    grad_weight = (g * xhat).sum(dim=0)
    grad_input = weight * invstd * (g - grad_bias / n - xhat * grad_weight / n)
    return grad_input.to(input.dtype), grad_weight, grad_bias


def batch_norm_add_relu_reference(
    input: torch.Tensor, residual: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``relu(batch_norm(input) + residual)``: :func:`batch_norm_relu_reference` with
    ``residual [N, C]`` (input's dtype) added to the pre-activation, in the accumulation
    dtype, before the ReLU; ``out`` rounded once. The same statistics (of ``input`` alone)
    and the same roundings as the kernels: ``((x - mean) * scale + bias) + residual``."""
    pre, mean, invstd = _training_batch_norm(input, weight, bias, eps)
    return torch.relu(pre + residual.to(pre.dtype)).to(input.dtype), mean, invstd


def batch_norm_add_relu_backward_reference(
    grad_out: torch.Tensor,
    out: torch.Tensor,
    input: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    mean: torch.Tensor,
    invstd: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of ``batch_norm_add_relu``'s ``out`` given the forward's ``out`` and
    statistics: g = grad_out where ``out > 0`` (else 0; as torch's ReLU backward reads its
    result), ``grad_residual = g`` (input's dtype: exact, each value grad_out's or 0), and
    grad_input, grad_weight, grad_bias from g as in :func:`batch_norm_relu_backward_reference`.
    ``bias`` takes no part (the mask comes from ``out``) and is accepted for symmetry.

    Returns ``(grad_input [N, C], grad_residual [N, C], grad_weight [C], grad_bias [C])``.
    """
    del bias
    g_out = grad_out.to(mean.dtype)
    g = torch.where(out > 0, g_out, torch.zeros_like(g_out))
    grad_input, grad_weight, grad_bias = _batch_norm_backward(g, input, weight, mean, invstd)
    return grad_input, g.to(input.dtype), grad_weight, grad_bias


def batch_norm_relu_cat_reference(
    inputs: list[torch.Tensor], weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``batch_norm_relu`` of the columns' concatenation of ``inputs`` (each ``[N, C_i]``):
    batch norm normalises each column on its own, so this is the concatenation made, then
    normalised. ``weight``, ``bias`` and the returned statistics are ``[sum C_i]``."""
    return batch_norm_relu_reference(torch.cat(list(inputs), dim=1), weight, bias, eps)
