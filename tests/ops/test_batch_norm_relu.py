"""batch_norm_relu: the compiled kernels against the reference, torch's F.batch_norm + relu
and a float64 oracle; numerical robustness of the variance; gradients (the backward op,
torch autograd, gradcheck); registration (opcheck, torch.compile); argument errors; CUDA
against the CPU kernel."""

from __future__ import annotations

import importlib

import pytest
import torch
import torch.nn.functional as F

import pillar_ext
from pillar_ext import _loader
from pillar_ext.reference.batch_norm_relu import (
    accumulation_dtype,
    batch_norm_relu_backward_reference,
    batch_norm_relu_reference,
)

bn_module = importlib.import_module("pillar_ext.ops.batch_norm_relu")

DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]
needs_compiled = pytest.mark.skipif(not _loader.LOADED, reason="pillar_ext._C is not built")

# (rtol, atol) for tensors in each input dtype: about one rounding of the output.
TOL = {
    torch.float16: (2e-3, 2e-3),
    torch.bfloat16: (1.6e-2, 1.6e-2),
    torch.float32: (1e-5, 1e-5),
    torch.float64: (1e-10, 1e-10),
}
# Statistics and parameter gradients are in the accumulation dtype.
ACC_TOL = {torch.float32: (1e-5, 1e-5), torch.float64: (1e-10, 1e-10)}

# N in {2, 3, 1000, 70000} x C in {1, 6, 37, 128, 384}: the 16-byte vector path (C a
# multiple of 8 / 4 / 2 channels) and the scalar one (1, 37, and 6 for 16-bit and 32-bit).
SHAPES = [(n, c) for n in (2, 3, 1000) for c in (1, 6, 37, 128, 384)] + [(70000, c) for c in (1, 37, 128)]
SHAPES += [pytest.param((70000, 384), marks=pytest.mark.slow)]


def make_inputs(n: int, c: int, dtype: torch.dtype, device="cpu", seed: int = 0):
    """x with a per-channel offset and spread (so that the statistics matter), weight with
    both signs, bias."""
    g = torch.Generator().manual_seed(seed)
    acc = accumulation_dtype(dtype)
    loc = torch.randn(c, generator=g, dtype=torch.float64) * 3
    spread = torch.rand(c, generator=g, dtype=torch.float64) * 2 + 0.5
    x = (torch.randn(n, c, generator=g, dtype=torch.float64) * spread + loc).to(dtype)
    weight = (torch.randn(c, generator=g, dtype=torch.float64) + 0.5).to(acc)
    bias = (torch.randn(c, generator=g, dtype=torch.float64) * 0.5).to(acc)
    return x.to(device), weight.to(device), bias.to(device)


def oracle_forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float):
    """float64 statistics of the (already rounded) input values, and the output from them."""
    x64 = x.double()
    mean = x64.mean(0)
    var = (x64 - mean).square().mean(0)
    invstd = 1 / torch.sqrt(var + eps)
    out = torch.relu((x64 - mean) * invstd * weight.double() + bias.double())
    return out, mean, invstd


def oracle_backward(grad_out, x, weight, bias, mean, invstd):
    """The backward formula in float64, with the ReLU mask taken from the accumulation-dtype
    pre-activation (rounded as the kernels round it), so that the mask is theirs."""
    acc = mean.dtype
    pre = (x.to(acc) - mean) * (weight * invstd) + bias
    g = torch.where(pre > 0, grad_out.double(), 0.0)
    xhat = (x.double() - mean.double()) * invstd.double()
    n = x.shape[0]
    grad_bias = g.sum(0)
    grad_weight = (g * xhat).sum(0)
    grad_input = (weight * invstd).double() * (g - grad_bias / n - xhat * grad_weight / n)
    return grad_input, grad_weight, grad_bias


def torch_batch_norm_relu(x, weight, bias, eps=1e-5):
    """What the model runs today."""
    return torch.relu(F.batch_norm(x, None, None, weight, bias, training=True, eps=eps))


def close(actual, expected, dtype, **kw):
    rtol, atol = TOL[dtype] if dtype in TOL else ACC_TOL[dtype]
    torch.testing.assert_close(actual.cpu().double(), expected.cpu().double(), rtol=rtol, atol=atol, **kw)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_forward_matches_oracle_reference_and_torch(shape, dtype):
    n, c = shape
    x, weight, bias = make_inputs(n, c, dtype)
    out, mean, invstd = pillar_ext.batch_norm_relu(x, weight, bias)
    acc = accumulation_dtype(dtype)
    assert out.shape == (n, c) and out.dtype == dtype
    assert mean.shape == invstd.shape == (c,) and mean.dtype == invstd.dtype == acc
    want_out, want_mean, want_invstd = oracle_forward(x, weight, bias, 1e-5)
    close(mean, want_mean, acc)
    close(invstd, want_invstd, acc)
    close(out, want_out, dtype)
    ref_out, ref_mean, ref_invstd = batch_norm_relu_reference(x, weight, bias, 1e-5)
    close(out, ref_out, dtype)
    close(mean, ref_mean, acc)
    close(invstd, ref_invstd, acc)
    # torch's float32 CPU kernel is itself off by ~3e-5 at 70,000 rows (the oracle above
    # holds ours to 1e-5): a looser bound against it.
    peer = torch_batch_norm_relu(x, weight, bias)
    if dtype == torch.float32:
        torch.testing.assert_close(out, peer, rtol=1e-4, atol=1e-4)
    else:
        close(out, peer, dtype)


def test_variance_is_robust_to_a_large_mean():
    # Rows of 1000 + 0.01 * randn in float32: E[x^2] - E[x]^2 loses every digit of the
    # variance (1e-4 against 1e6, whose float32 spacing is 0.06); Welford and Chan's merge
    # keep it to well under 1e-3.
    n, c = 70000, 8
    x = 1000 + 0.01 * torch.randn(n, c)
    ones, zeros = torch.ones(c), torch.zeros(c)
    _, mean, invstd = pillar_ext.batch_norm_relu(x, ones, zeros, eps=0.0)
    var = 1 / invstd.double() ** 2
    want = x.double().var(0, unbiased=False)
    assert ((var - want).abs() / want).max() < 1e-3
    assert ((mean.double() - x.double().mean(0)).abs() < 1e-4).all()
    # The naive formula on the same float32 data is far off: the test can tell them apart.
    naive = (x * x).mean(0) - x.mean(0) ** 2
    assert ((naive.double() - want).abs() / want).max() > 1e-3
    # And the output is the normalised data, not noise.
    out, _, _ = pillar_ext.batch_norm_relu(x, ones, zeros, eps=0.0)
    torch.testing.assert_close(out.double(), oracle_forward(x, ones, zeros, 0.0)[0], rtol=0, atol=2e-2)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", [(2, 6), (3, 37), (1000, 128), (70000, 37), (1000, 384)], ids=str)
def test_backward_op_matches_oracle_and_reference(shape, dtype):
    n, c = shape
    x, weight, bias = make_inputs(n, c, dtype, seed=1)
    grad_out = torch.randn(n, c).to(dtype)
    _, mean, invstd = pillar_ext.batch_norm_relu(x, weight, bias)
    args = (grad_out, x, weight, bias, mean, invstd)
    if _loader.LOADED:
        grad_input, grad_weight, grad_bias = torch.ops.pillar_ext.batch_norm_relu_backward(*args)
    else:
        grad_input, grad_weight, grad_bias = batch_norm_relu_backward_reference(*args)
    acc = accumulation_dtype(dtype)
    assert grad_input.dtype == dtype and grad_weight.dtype == grad_bias.dtype == acc
    want_input, want_weight, want_bias = oracle_backward(*args)
    # Sums over N rows: scale the tolerance by their magnitude.
    scale = max(1.0, float(want_weight.abs().max()), float(want_bias.abs().max()))
    rtol, atol = ACC_TOL[acc]
    torch.testing.assert_close(grad_weight.double(), want_weight, rtol=rtol, atol=atol * scale)
    torch.testing.assert_close(grad_bias.double(), want_bias, rtol=rtol, atol=atol * scale)
    close(grad_input, want_input, dtype)
    ref = batch_norm_relu_backward_reference(*args)
    close(grad_input, ref[0], dtype)
    # The reference sums in the accumulation dtype (float32 for most): a looser bound.
    sum_tol = 1e-4 if acc == torch.float32 else 1e-9
    torch.testing.assert_close(grad_weight, ref[1], rtol=sum_tol, atol=sum_tol * scale)
    torch.testing.assert_close(grad_bias, ref[2], rtol=sum_tol, atol=sum_tol * scale)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", [(3, 6), (500, 37), (2000, 128)], ids=str)
def test_autograd_matches_torch_batch_norm_relu(shape, dtype, device):
    n, c = shape
    x, weight, bias = make_inputs(n, c, dtype, device, seed=2)
    grad_out = torch.randn(n, c).to(dtype).to(device)
    leaves = [t.clone().requires_grad_() for t in (x, weight, bias)]
    out, mean, invstd = pillar_ext.batch_norm_relu(*leaves)
    assert out.requires_grad and not mean.requires_grad and not invstd.requires_grad
    out.backward(grad_out)
    peers = [t.clone().requires_grad_() for t in (x, weight, bias)]
    torch_batch_norm_relu(*peers).backward(grad_out)
    acc = accumulation_dtype(dtype)
    close(leaves[0].grad, peers[0].grad, dtype)
    # Parameter gradients are sums over the rows, of the input dtype's gradient in torch.
    scale = max(1.0, float(peers[1].grad.abs().max()))
    rtol, atol = TOL[dtype] if dtype != torch.float32 else (1e-4, 1e-4)
    torch.testing.assert_close(leaves[1].grad.double(), peers[1].grad.double(), rtol=rtol, atol=atol * scale)
    torch.testing.assert_close(leaves[2].grad.double(), peers[2].grad.double(), rtol=rtol, atol=atol * scale)
    assert leaves[1].grad.dtype == leaves[2].grad.dtype == acc


def test_gradcheck_float64():
    x, weight, bias = make_inputs(7, 3, torch.float64, seed=3)
    args = tuple(t.clone().requires_grad_() for t in (x, weight, bias))
    assert torch.autograd.gradcheck(lambda *a: pillar_ext.batch_norm_relu(*a, eps=1e-3)[0], args)
    # Also through the reference (the fallback), which torch differentiates itself.
    assert torch.autograd.gradcheck(lambda *a: batch_norm_relu_reference(*a, 1e-3)[0], args)


def test_gradients_ignore_the_statistics_outputs():
    # mean and invstd carry no gradient: a loss that adds them changes nothing.
    x, weight, bias = make_inputs(50, 5, torch.float32, seed=4)
    grads = []
    for with_stats in (False, True):
        leaf = x.clone().requires_grad_()
        out, mean, invstd = pillar_ext.batch_norm_relu(leaf, weight, bias)
        loss = (out * out).sum() + ((mean.sum() + invstd.sum()) if with_stats else 0)
        loss.backward()
        grads.append(leaf.grad)
    assert torch.equal(grads[0], grads[1])


def test_float32_weight_with_float64_input_is_cast():
    x, weight, bias = make_inputs(40, 4, torch.float64, seed=5)
    w32 = weight.float().requires_grad_()
    b32 = bias.float().requires_grad_()
    out, mean, _ = pillar_ext.batch_norm_relu(x, w32, b32)
    assert out.dtype == mean.dtype == torch.float64
    want, _, _ = pillar_ext.batch_norm_relu(x, w32.detach().double(), b32.detach().double())
    assert torch.equal(out, want)
    out.sum().backward()
    assert w32.grad.dtype == b32.grad.dtype == torch.float32


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_misaligned_and_non_contiguous_inputs(dtype):
    # A contiguous view one element into a larger buffer (rows not 16-byte aligned: the
    # CUDA kernels' scalar path) is used as it is; a transposed input is copied to a
    # contiguous one by the wrapper. Both give the aligned copy's result, bit for bit on the
    # CPU (the same values in the same fixed chunks).
    n, c = 1000, 128
    x, weight, bias = make_inputs(n, c, dtype, seed=6)
    buffer = torch.empty(n * c + 1, dtype=dtype)
    buffer[1:] = x.flatten()
    shifted = buffer[1:].view(n, c)
    assert shifted.is_contiguous() and shifted.data_ptr() % 16 != 0
    transposed = x.t().contiguous().t()
    assert not transposed.is_contiguous()
    want = pillar_ext.batch_norm_relu(x, weight, bias)
    for variant in (shifted, transposed):
        got = pillar_ext.batch_norm_relu(variant, weight, bias)
        for a, b in zip(got, want):
            assert torch.equal(a, b)


@needs_compiled
def test_cpu_result_does_not_depend_on_the_thread_count():
    x, weight, bias = make_inputs(70000, 37, torch.float32, seed=7)
    grad_out = torch.randn(70000, 37)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, max(2, before)):
            torch.set_num_threads(threads)
            out, mean, invstd = torch.ops.pillar_ext.batch_norm_relu(x, weight, bias, 1e-5)
            grads = torch.ops.pillar_ext.batch_norm_relu_backward(grad_out, x, weight, bias, mean, invstd)
            results.append((out, mean, invstd, *grads))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize("device", DEVICES)
def test_nan_and_inf_propagate_per_channel_as_in_torch(device):
    x, weight, bias = make_inputs(300, 4, torch.float32, device, seed=8)
    x[17, 0] = float("nan")
    x[40, 2] = float("inf")
    out, mean, invstd = pillar_ext.batch_norm_relu(x, weight, bias)
    want = torch_batch_norm_relu(x, weight, bias)
    assert torch.equal(out.isnan(), want.isnan())
    assert out[:, 0].isnan().all() and out[:, 2].isnan().all()
    assert mean[0].isnan() and invstd[2].isnan()
    # The other channels are untouched by them: bit for bit on the CPU (channels are
    # independent there); on CUDA a 2-channel input takes another thread layout (the
    # scalar path), whose Welford steps round differently.
    clean = pillar_ext.batch_norm_relu(x[:, [1, 3]], weight[[1, 3]], bias[[1, 3]])
    if device == "cpu":
        assert torch.equal(out[:, [1, 3]], clean[0]) and torch.equal(mean[[1, 3]], clean[1])
    else:
        close(out[:, [1, 3]], clean[0], torch.float32)
        close(mean[[1, 3]], clean[1], torch.float32)
    assert torch.isfinite(out[:, [1, 3]]).all()


@pytest.mark.parametrize("device", DEVICES)
def test_zero_channels_and_zero_eps(device):
    x = torch.randn(5, 0, device=device)
    empty = torch.empty(0, device=device)
    out, mean, invstd = pillar_ext.batch_norm_relu(x, empty, empty)
    assert out.shape == (5, 0) and mean.shape == invstd.shape == (0,)
    leaf = x.clone().requires_grad_()
    out, _, _ = pillar_ext.batch_norm_relu(leaf, empty, empty)
    out.sum().backward()
    assert leaf.grad.shape == (5, 0)
    # eps == 0 is allowed (torch's F.batch_norm refuses it in training): a constant channel
    # then has invstd = inf and a NaN output, as the reference computes.
    x = torch.randn(6, 2, device=device)
    x[:, 1] = 3.0
    ones, zeros = torch.ones(2, device=device), torch.zeros(2, device=device)
    out, _, invstd = pillar_ext.batch_norm_relu(x, ones, zeros, eps=0)
    assert torch.isinf(invstd[1]) and out[:, 1].isnan().all() and torch.isfinite(out[:, 0]).all()
    ref_out, _, ref_invstd = batch_norm_relu_reference(x, ones, zeros, 0.0)
    assert torch.equal(out.isnan(), ref_out.isnan()) and torch.equal(invstd.isinf(), ref_invstd.isinf())


def test_reference_fallback_path(monkeypatch):
    # With the compiled op switched off the wrapper runs the reference: same results, and
    # torch's autograd differentiates it.
    x, weight, bias = make_inputs(400, 12, torch.float32, seed=9)
    compiled = pillar_ext.batch_norm_relu(x, weight, bias)
    monkeypatch.setattr(bn_module, "use_compiled", lambda *a: False)
    leaf = x.clone().requires_grad_()
    fallback = pillar_ext.batch_norm_relu(leaf, weight, bias)
    for a, b in zip(fallback, compiled):
        close(a.detach(), b, torch.float32)
    assert not fallback[1].requires_grad and not fallback[2].requires_grad
    grad_out = torch.randn(400, 12)
    fallback[0].backward(grad_out)
    want = oracle_backward(grad_out, x, weight, bias, fallback[1], fallback[2])[0]
    close(leaf.grad, want, torch.float32)


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64], ids=str)
def test_opcheck(dtype, device):
    x, weight, bias = make_inputs(40, 16, dtype, device, seed=10)
    leaves = tuple(t.clone().requires_grad_() for t in (x, weight, bias))
    torch.library.opcheck(torch.ops.pillar_ext.batch_norm_relu.default, (*leaves, 1e-5))
    _, mean, invstd = torch.ops.pillar_ext.batch_norm_relu(x, weight, bias, 1e-5)
    grad_out = torch.randn(40, 16).to(dtype).to(device)
    torch.library.opcheck(
        torch.ops.pillar_ext.batch_norm_relu_backward.default, (grad_out, x, weight, bias, mean, invstd)
    )


@pytest.mark.slow
@needs_compiled
def test_torch_compile_fullgraph_forward_and_backward():
    x, weight, bias = make_inputs(300, 24, torch.float32, seed=11)

    def block(inp, w, b):
        out, mean, invstd = pillar_ext.batch_norm_relu(inp, w, b, eps=1e-3)
        return out * 2 + mean, invstd

    compiled = torch.compile(block, fullgraph=True)
    results = []
    for fn in (compiled, block):
        leaves = [t.clone().requires_grad_() for t in (x, weight, bias)]
        y, invstd = fn(*leaves)
        (y * y).sum().backward()
        results.append((y.detach(), invstd, *(t.grad for t in leaves)))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda: pillar_ext.batch_norm_relu([[1.0, 2.0]], torch.ones(2), torch.zeros(2)),
            "input must be a torch.Tensor",
        ),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(4), torch.ones(4), torch.zeros(4)), "input must have 2 dim"),
        (
            lambda: pillar_ext.batch_norm_relu(torch.ones(4, 2, dtype=torch.int32), torch.ones(2), torch.zeros(2)),
            "input must have dtype",
        ),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(1, 3), torch.ones(3), torch.zeros(3)), "at least 2 rows"),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(0, 3), torch.ones(3), torch.zeros(3)), "at least 2 rows"),
        (
            lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(4), torch.zeros(3)),
            r"weight must have shape \[C\]",
        ),
        (
            lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(1, 3), torch.zeros(3)),
            "weight must have 1 dim",
        ),
        (
            lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(2)),
            r"bias must have shape \[C\]",
        ),
        (
            lambda: pillar_ext.batch_norm_relu(
                torch.ones(4, 3, dtype=torch.bfloat16), torch.ones(3, dtype=torch.bfloat16), torch.zeros(3)
            ),
            "weight must have dtype in \\(float32\\)",
        ),
        (
            lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3, dtype=torch.float64), torch.zeros(3)),
            "weight must have dtype",
        ),
        (
            lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(3, dtype=torch.float16)),
            "bias must have dtype",
        ),
        (
            lambda: pillar_ext.batch_norm_relu(
                torch.ones(4, 3, dtype=torch.float64), torch.ones(3, dtype=torch.float16), torch.zeros(3)
            ),
            r"weight must have dtype in \(float64, float32\)",
        ),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(3), eps=-1e-5), "eps"),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(3), eps=float("nan")), "eps"),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(3), eps=float("inf")), "eps"),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(3), eps="1e-5"), "eps"),
        (lambda: pillar_ext.batch_norm_relu(torch.ones(4, 3), torch.ones(3), torch.zeros(3), eps=True), "eps"),
    ],
)
def test_bad_arguments_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@needs_compiled
def test_cpu_kernel_checks_its_arguments():
    op = torch.ops.pillar_ext
    w, b = torch.ones(3), torch.zeros(3)
    with pytest.raises(RuntimeError, match="batch_norm_relu: input must be 2-D"):
        op.batch_norm_relu(torch.ones(3), w, b, 1e-5)
    with pytest.raises(RuntimeError, match="training statistics need at least 2 rows"):
        op.batch_norm_relu(torch.ones(1, 3), w, b, 1e-5)
    with pytest.raises(RuntimeError, match="weight must be Float for BFloat16 input"):
        op.batch_norm_relu(torch.ones(4, 3, dtype=torch.bfloat16), w.bfloat16(), b, 1e-5)
    with pytest.raises(RuntimeError, match=r"bias must be 1-D \[C\] with C = 3"):
        op.batch_norm_relu(torch.ones(4, 3), w, torch.zeros(4), 1e-5)
    with pytest.raises(RuntimeError, match="eps must be a finite float >= 0"):
        op.batch_norm_relu(torch.ones(4, 3), w, b, -1.0)
    x = torch.randn(4, 3)
    _, mean, invstd = op.batch_norm_relu(x, w, b, 1e-5)
    with pytest.raises(RuntimeError, match="grad_out must have the shape of input"):
        op.batch_norm_relu_backward(torch.ones(4, 2), x, w, b, mean, invstd)
    with pytest.raises(RuntimeError, match="grad_out must have the dtype of input"):
        op.batch_norm_relu_backward(torch.ones(4, 3, dtype=torch.float64), x, w, b, mean, invstd)
    with pytest.raises(RuntimeError, match="invstd must be Float"):
        op.batch_norm_relu_backward(torch.ones(4, 3), x, w, b, mean, invstd.double())


# CUDA: against the CPU kernel (and so, through the tests above, the reference and torch).


def cuda_against_cpu(x, weight, bias, grad_out):
    """Forward on both devices; the backward on both given the CPU's statistics, so that
    both recompute the same ReLU mask (the pre-activation rounds identically on each)."""
    dtype = x.dtype
    acc = accumulation_dtype(dtype)
    cpu = torch.ops.pillar_ext.batch_norm_relu(x, weight, bias, 1e-5)
    on_gpu = [t.cuda() for t in (x, weight, bias)]
    gpu = pillar_ext.batch_norm_relu(*on_gpu)
    close(gpu[1], cpu[1], acc)
    close(gpu[2], cpu[2], acc)
    close(gpu[0], cpu[0], dtype)
    _, mean, invstd = cpu
    cpu_grads = torch.ops.pillar_ext.batch_norm_relu_backward(grad_out, x, weight, bias, mean, invstd)
    gpu_grads = torch.ops.pillar_ext.batch_norm_relu_backward(grad_out.cuda(), *on_gpu, mean.cuda(), invstd.cuda())
    close(gpu_grads[0], cpu_grads[0], dtype)
    scale = max(1.0, float(cpu_grads[1].abs().max()), float(cpu_grads[2].abs().max()))
    sum_tol = 1e-5 if acc == torch.float32 else 1e-10
    for a, b in zip(gpu_grads[1:], cpu_grads[1:]):
        torch.testing.assert_close(a.cpu(), b, rtol=sum_tol, atol=sum_tol * scale)
    return gpu


@pytest.mark.cuda
@needs_compiled
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize(
    "shape, offset",
    [
        ((2, 6), 0),
        ((3, 384), 1),
        ((1000, 128), 0),  # vector path
        ((1000, 128), 1),  # rows misaligned: scalar path
        ((70000, 1), 0),
        ((70000, 37), 0),
        ((70000, 128), 0),
        ((70000, 384), 1),
        ((3000, 1030), 0),  # many channel groups (grid.y)
    ],
    ids=str,
)
def test_cuda_matches_cpu(dtype, shape, offset):
    n, c = shape
    x, weight, bias = make_inputs(n, c, dtype, seed=n + c + offset)
    if offset:
        buffer = torch.empty(n * c + offset, dtype=dtype)
        buffer[offset:] = x.flatten()
        x = buffer[offset:].view(n, c)
    grad_out = torch.randn(n, c).to(dtype)
    if offset:
        # Keep the misalignment on the GPU too: .cuda() of the view would copy it aligned.
        gpu_buffer = buffer.cuda()
        gx = gpu_buffer[offset:].view(n, c)
        assert gx.data_ptr() % 16 != 0
        cpu = torch.ops.pillar_ext.batch_norm_relu(x, weight, bias, 1e-5)
        gpu = pillar_ext.batch_norm_relu(gx, weight.cuda(), bias.cuda())
        for a, b, t in zip(gpu, cpu, (dtype, accumulation_dtype(dtype), accumulation_dtype(dtype))):
            close(a, b, t)
        g_buffer = torch.empty(n * c + offset, dtype=dtype, device="cuda")
        g_buffer[offset:] = grad_out.flatten().cuda()
        ggo = g_buffer[offset:].view(n, c)
        _, mean, invstd = cpu
        cg = torch.ops.pillar_ext.batch_norm_relu_backward(grad_out, x, weight, bias, mean, invstd)
        gg = torch.ops.pillar_ext.batch_norm_relu_backward(
            ggo, gx, weight.cuda(), bias.cuda(), mean.cuda(), invstd.cuda()
        )
        close(gg[0], cg[0], dtype)
        scale = max(1.0, float(cg[1].abs().max()), float(cg[2].abs().max()))
        tol = 1e-5 if accumulation_dtype(dtype) == torch.float32 else 1e-10
        for a, b in zip(gg[1:], cg[1:]):
            torch.testing.assert_close(a.cpu(), b, rtol=tol, atol=tol * scale)
    else:
        cuda_against_cpu(x, weight, bias, grad_out)


@pytest.mark.cuda
@needs_compiled
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=str)
def test_cuda_matches_cpu_at_training_scale(dtype):
    # The per-point MLP's shape: 1.2M points x 128 channels.
    n, c = 1_200_000, 128
    x, weight, bias = make_inputs(n, c, dtype, seed=12)
    grad_out = torch.randn(n, c).to(dtype)
    gpu = cuda_against_cpu(x, weight, bias, grad_out)
    want = oracle_forward(x, weight, bias, 1e-5)
    close(gpu[1], want[1], torch.float32)
    close(gpu[2], want[2], torch.float32)


@pytest.mark.cuda
@needs_compiled
def test_cuda_variance_is_robust_to_a_large_mean():
    n, c = 1_200_000, 128
    x = (1000 + 0.01 * torch.randn(n, c)).cuda()
    ones, zeros = torch.ones(c, device="cuda"), torch.zeros(c, device="cuda")
    _, mean, invstd = pillar_ext.batch_norm_relu(x, ones, zeros, eps=0.0)
    var = 1 / invstd.double() ** 2
    want = x.double().var(0, unbiased=False)
    assert ((var - want).abs() / want).max() < 1e-3
    naive = (x * x).mean(0) - x.mean(0) ** 2
    assert ((naive.double() - want).abs() / want).max() > 1e-3


@pytest.mark.cuda
@needs_compiled
def test_cuda_autograd_and_graph_capture():
    x, weight, bias = make_inputs(5000, 128, torch.bfloat16, "cuda", seed=13)
    leaves = [t.clone().requires_grad_() for t in (x, weight, bias)]
    out, _, _ = pillar_ext.batch_norm_relu(*leaves)
    grad_out = torch.randn_like(out)
    out.backward(grad_out)
    peers = [t.clone().requires_grad_() for t in (x, weight, bias)]
    torch_batch_norm_relu(*peers).backward(grad_out)
    close(leaves[0].grad, peers[0].grad, torch.bfloat16)
    # Capture: the op allocates its partials inside; a replay recomputes from new data.
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = torch.ops.pillar_ext.batch_norm_relu(x, weight, bias, 1e-5)
    x.copy_(make_inputs(5000, 128, torch.bfloat16, "cuda", seed=14)[0])
    graph.replay()
    expected = torch.ops.pillar_ext.batch_norm_relu(x, weight, bias, 1e-5)
    for a, b in zip(captured, expected):
        assert torch.equal(a, b)  # deterministic: no atomics


@pytest.mark.cuda
def test_cuda_device_mismatch_is_reported():
    with pytest.raises(ValueError, match="weight on cpu"):
        pillar_ext.batch_norm_relu(torch.ones(4, 3, device="cuda"), torch.ones(3), torch.zeros(3, device="cuda"))
