"""batch_norm_relu_cat: batch_norm_relu of several inputs' concatenated columns, written
straight into the concatenation. Against batch_norm_relu of the concatenation and of each
input (the same kernels per segment: bit for bit), gradients (gradcheck, autograd with
some inputs frozen), registration (opcheck), argument errors, the reference fallback, and
CUDA against the CPU."""

from __future__ import annotations

import importlib

import pytest
import torch

import pillar_ext
from pillar_ext import _loader
from pillar_ext.reference.batch_norm_relu import accumulation_dtype

bn_module = importlib.import_module("pillar_ext.ops.batch_norm_relu")
needs_compiled = pytest.mark.skipif(not _loader.LOADED, reason="pillar_ext._C is not built")
DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
# Widths: the view CNNs' three 128-channel branches (16-byte vectors), odd widths (the
# scalar path), one 1-channel input, and an empty one among others.
WIDTHS = [(128, 128, 128), (3, 5, 4), (1,), (0, 6), (8, 37, 16)]


def make_inputs(n: int, widths, dtype: torch.dtype, device="cpu", seed: int = 0):
    """Inputs [n, c] with per-channel offsets and spreads, and the concatenated weight and
    bias (both signs of weight)."""
    g = torch.Generator().manual_seed(seed)
    acc = accumulation_dtype(dtype)
    inputs = []
    for c in widths:
        loc = torch.randn(c, generator=g, dtype=torch.float64) * 3
        spread = torch.rand(c, generator=g, dtype=torch.float64) * 2 + 0.5
        inputs.append((torch.randn(n, c, generator=g, dtype=torch.float64) * spread + loc).to(dtype).to(device))
    total = sum(widths)
    weight = (torch.randn(total, generator=g, dtype=torch.float64) + 0.5).to(acc).to(device)
    bias = (torch.randn(total, generator=g, dtype=torch.float64) * 0.5).to(acc).to(device)
    return inputs, weight, bias


def per_input(inputs, weight, bias, eps=1e-5):
    """batch_norm_relu of each input with its slice of the parameters, concatenated."""
    outs, means, invstds, start = [], [], [], 0
    for x in inputs:
        end = start + x.shape[1]
        out, mean, invstd = pillar_ext.batch_norm_relu(x, weight[start:end], bias[start:end], eps)
        outs.append(out), means.append(mean), invstds.append(invstd)
        start = end
    return torch.cat(outs, 1), torch.cat(means), torch.cat(invstds)


def assert_equal(actual, expected):
    torch.testing.assert_close(actual, expected, rtol=0, atol=0, equal_nan=True)


@needs_compiled
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("widths", WIDTHS, ids=str)
@pytest.mark.parametrize("n", [2, 1500])
def test_cpu_equals_batch_norm_relu_of_the_concatenation_bit_for_bit(n, widths, dtype):
    inputs, weight, bias = make_inputs(n, widths, dtype, seed=n + sum(widths))
    got = pillar_ext.batch_norm_relu_cat(inputs, weight, bias)
    whole = pillar_ext.batch_norm_relu(torch.cat(inputs, 1), weight, bias)
    for a, b in zip(got, whole):
        assert_equal(a, b)
    for a, b in zip(got, per_input(inputs, weight, bias)):
        assert_equal(a, b)


@needs_compiled
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("widths", [(128, 128, 128), (3, 5, 4), (0, 6)], ids=str)
def test_gradients_equal_those_through_the_concatenation(widths, dtype):
    """Every input's gradient (its own contiguous [N, C_i]), weight's and bias's, as
    batch_norm_relu on torch.cat(inputs) gives them, bit for bit."""
    inputs, weight, bias = make_inputs(700, widths, dtype, seed=3)
    grad_out = torch.randn(700, sum(widths), generator=torch.Generator().manual_seed(4)).to(dtype)
    leaves = [x.clone().requires_grad_() for x in inputs]
    w, b = weight.clone().requires_grad_(), bias.clone().requires_grad_()
    pillar_ext.batch_norm_relu_cat(leaves, w, b)[0].backward(grad_out)
    cat_leaves = [x.clone().requires_grad_() for x in inputs]
    cw, cb = weight.clone().requires_grad_(), bias.clone().requires_grad_()
    pillar_ext.batch_norm_relu(torch.cat(cat_leaves, 1), cw, cb)[0].backward(grad_out)
    for leaf, cat_leaf in zip(leaves, cat_leaves):
        assert leaf.grad.is_contiguous()
        assert_equal(leaf.grad, cat_leaf.grad)
    assert_equal(w.grad, cw.grad)
    assert_equal(b.grad, cb.grad)


@needs_compiled
def test_gradcheck_float64_and_frozen_inputs():
    inputs, weight, bias = make_inputs(30, (3, 2, 4), torch.float64, seed=5)
    leaves = [x.requires_grad_() for x in inputs]
    w, b = weight.requires_grad_(), bias.requires_grad_()
    assert torch.autograd.gradcheck(
        lambda x0, x1, x2, w, b: pillar_ext.batch_norm_relu_cat([x0, x1, x2], w, b)[0], (*leaves, w, b)
    )
    frozen = [leaves[0].detach().clone().requires_grad_(), leaves[1].detach(), leaves[2].detach().clone()]
    frozen[2].requires_grad_()
    out, mean, invstd = pillar_ext.batch_norm_relu_cat(frozen, w.detach(), b.detach())
    assert not mean.requires_grad and not invstd.requires_grad
    out.sum().backward()
    assert frozen[1].grad is None and frozen[0].grad is not None and frozen[2].grad is not None


@needs_compiled
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_opcheck(dtype, device):
    inputs, weight, bias = make_inputs(40, (16, 8), dtype, device, seed=6)
    leaves = [x.clone().requires_grad_() for x in inputs]
    args = (leaves, weight.clone().requires_grad_(), bias.clone().requires_grad_(), 1e-5)
    torch.library.opcheck(torch.ops.pillar_ext.batch_norm_relu_cat.default, args)
    _, mean, invstd = torch.ops.pillar_ext.batch_norm_relu_cat(inputs, weight, bias, 1e-5)
    grad_out = torch.randn(40, 24).to(dtype).to(device)
    torch.library.opcheck(
        torch.ops.pillar_ext.batch_norm_relu_cat_backward.default, (grad_out, inputs, weight, bias, mean, invstd)
    )


def test_reference_fallback_path(monkeypatch):
    inputs, weight, bias = make_inputs(300, (4, 6), torch.float32, seed=7)
    expected = pillar_ext.batch_norm_relu(torch.cat(inputs, 1), weight, bias)
    monkeypatch.setattr(bn_module, "use_compiled", lambda *a: False)
    leaves = [x.clone().requires_grad_() for x in inputs]
    got = pillar_ext.batch_norm_relu_cat(leaves, weight, bias)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a.detach(), b, rtol=1e-5, atol=1e-5)
    got[0].sum().backward()
    assert all(leaf.grad.shape == leaf.shape for leaf in leaves)


_X = torch.randn(10, 4)
_W = torch.ones(8)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pillar_ext.batch_norm_relu_cat([], _W, _W), "non-empty list"),
        (lambda: pillar_ext.batch_norm_relu_cat(_X, _W, _W), "non-empty list"),
        (lambda: pillar_ext.batch_norm_relu_cat([_X, torch.randn(10)], _W, _W), r"inputs\[1\]"),
        (lambda: pillar_ext.batch_norm_relu_cat([_X, torch.randn(9, 4)], _W, _W), r"inputs\[1\] must have the rows"),
        (
            lambda: pillar_ext.batch_norm_relu_cat([_X, _X.double()], _W, _W),
            r"inputs\[1\] must have the rows and dtype",
        ),
        (lambda: pillar_ext.batch_norm_relu_cat([_X, _X.long()], _W, _W), r"inputs\[1\]"),
        (lambda: pillar_ext.batch_norm_relu_cat([_X[:1], _X[:1]], _W, _W), "at least 2 rows"),
        (lambda: pillar_ext.batch_norm_relu_cat([_X, _X], torch.ones(4), _W), r"weight must have shape \[C\] = \[8\]"),
        (lambda: pillar_ext.batch_norm_relu_cat([_X, _X], _W, torch.ones(9)), r"bias must have shape \[C\] = \[8\]"),
        (lambda: pillar_ext.batch_norm_relu_cat([_X, _X], _W, _W, eps=-1.0), "eps"),
    ],
)
def test_bad_arguments_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@needs_compiled
def test_cpu_kernel_checks_its_arguments():
    op = torch.ops.pillar_ext.batch_norm_relu_cat
    with pytest.raises(RuntimeError, match="at least one"):
        op([], _W, _W, 1e-5)
    with pytest.raises(RuntimeError, match=r"inputs\[1\] must have the rows"):
        op([_X, torch.randn(9, 4)], _W, _W, 1e-5)
    with pytest.raises(RuntimeError, match="summed columns"):
        op([_X, _X], torch.ones(5), _W, 1e-5)
    _, mean, invstd = op([_X, _X], _W, _W, 1e-5)
    with pytest.raises(RuntimeError, match=r"grad_out must be \[N, sum of C_i\]"):
        torch.ops.pillar_ext.batch_norm_relu_cat_backward(torch.randn(10, 7), [_X, _X], _W, _W, mean, invstd)


@pytest.mark.cuda
@needs_compiled
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("widths", [(128, 128, 128), (8, 37, 16), (3, 5, 4)], ids=str)
def test_cuda_matches_per_input_batch_norm_relu_and_the_cpu(widths, dtype):
    """On CUDA each segment is batch_norm_relu's launch of that input with the output's row
    stride: bit for bit the per-input op's result wherever the concatenation keeps the
    16-byte vector path (every width a multiple of the vector), and within rounding of the
    CPU kernel always, forward and backward."""
    n = 20000
    inputs, weight, bias = make_inputs(n, widths, dtype, seed=8)
    grad_out = torch.randn(n, sum(widths), generator=torch.Generator().manual_seed(9)).to(dtype)
    gpu_inputs = [x.cuda() for x in inputs]
    gpu = pillar_ext.batch_norm_relu_cat(gpu_inputs, weight.cuda(), bias.cuda())
    vec = 16 // torch.tensor([], dtype=dtype).element_size()
    if all(c % vec == 0 for c in widths):
        for a, b in zip(gpu, per_input(gpu_inputs, weight.cuda(), bias.cuda())):
            assert_equal(a, b)
    cpu = torch.ops.pillar_ext.batch_norm_relu_cat(inputs, weight, bias, 1e-5)
    tol = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2, torch.float32: 1e-5, torch.float64: 1e-10}
    acc_tol = 1e-5 if accumulation_dtype(dtype) == torch.float32 else 1e-10
    torch.testing.assert_close(gpu[0].cpu(), cpu[0], rtol=tol[dtype], atol=tol[dtype])
    for a, b in zip(gpu[1:], cpu[1:]):
        torch.testing.assert_close(a.cpu(), b, rtol=acc_tol, atol=acc_tol)
    # The backward with the CPU's statistics on both, so that both recompute the same mask.
    _, mean, invstd = cpu
    cg = torch.ops.pillar_ext.batch_norm_relu_cat_backward(grad_out, inputs, weight, bias, mean, invstd)
    gg = torch.ops.pillar_ext.batch_norm_relu_cat_backward(
        grad_out.cuda(), gpu_inputs, weight.cuda(), bias.cuda(), mean.cuda(), invstd.cuda()
    )
    for a, b in zip(gg[0], cg[0]):
        torch.testing.assert_close(a.cpu(), b, rtol=tol[dtype], atol=tol[dtype])
    scale = max(1.0, float(cg[1].abs().max()), float(cg[2].abs().max()))
    for a, b in zip(gg[1:], cg[1:]):
        torch.testing.assert_close(a.cpu(), b, rtol=acc_tol, atol=acc_tol * scale)
