"""batch_norm_add_relu: relu(batch_norm(input) + residual) in one op. Against the reference,
a float64 oracle and torch's F.batch_norm + add + relu; against batch_norm_relu (the same
statistics; a zero residual gives its output); the backward (the mask from the saved
output, grad_residual), autograd, gradcheck, opcheck, torch.compile; argument errors; the
reference fallback; CUDA against the CPU kernel."""

from __future__ import annotations

import importlib

import pytest
import torch
import torch.nn.functional as F

import pillar_ext
from pillar_ext import _loader
from pillar_ext.reference.batch_norm_relu import (
    accumulation_dtype,
    batch_norm_add_relu_backward_reference,
    batch_norm_add_relu_reference,
)

bn_module = importlib.import_module("pillar_ext.ops.batch_norm_relu")
needs_compiled = pytest.mark.skipif(not _loader.LOADED, reason="pillar_ext._C is not built")
DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]
# About one rounding of a tensor in each dtype; statistics and parameter gradients are in
# the accumulation dtype.
TOL = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2, torch.float32: 1e-5, torch.float64: 1e-10}
# The vector path (C a multiple of 8 / 4 / 2 channels) and the scalar one.
SHAPES = [(2, 6), (3, 37), (1000, 128), (1000, 1), (20000, 128), (20000, 37)]


def make_inputs(n: int, c: int, dtype: torch.dtype, device="cpu", seed: int = 0):
    """x with per-channel offsets and spreads, a residual of the shortcut's scale (both
    signs, so that the sum crosses zero where the normalised value alone would not), weight
    with both signs, bias."""
    g = torch.Generator().manual_seed(seed)
    acc = accumulation_dtype(dtype)
    loc = torch.randn(c, generator=g, dtype=torch.float64) * 3
    spread = torch.rand(c, generator=g, dtype=torch.float64) * 2 + 0.5
    x = (torch.randn(n, c, generator=g, dtype=torch.float64) * spread + loc).to(dtype)
    residual = (torch.randn(n, c, generator=g, dtype=torch.float64) * 0.8).to(dtype)
    weight = (torch.randn(c, generator=g, dtype=torch.float64) + 0.5).to(acc)
    bias = (torch.randn(c, generator=g, dtype=torch.float64) * 0.5).to(acc)
    return tuple(t.to(device) for t in (x, residual, weight, bias))


def oracle(x, residual, weight, bias, eps=1e-5):
    """float64 statistics of the (rounded) input and the output from them."""
    x64 = x.double()
    mean = x64.mean(0)
    invstd = 1 / torch.sqrt((x64 - mean).square().mean(0) + eps)
    out = torch.relu((x64 - mean) * invstd * weight.double() + bias.double() + residual.double())
    return out, mean, invstd


def torch_block(x, residual, weight, bias, eps=1e-5):
    """What a basic block runs without the op."""
    return torch.relu(F.batch_norm(x, None, None, weight, bias, training=True, eps=eps) + residual)


def close(actual, expected, dtype, scale: float = 1.0):
    tol = TOL[dtype]
    torch.testing.assert_close(actual.cpu().double(), expected.cpu().double(), rtol=tol, atol=tol * scale)


def assert_equal(actual, expected):
    torch.testing.assert_close(actual, expected, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_forward_matches_oracle_reference_and_torch(shape, dtype):
    n, c = shape
    x, residual, weight, bias = make_inputs(n, c, dtype, seed=n + c)
    out, mean, invstd = pillar_ext.batch_norm_add_relu(x, residual, weight, bias)
    acc = accumulation_dtype(dtype)
    assert out.shape == (n, c) and out.dtype == dtype
    assert mean.shape == invstd.shape == (c,) and mean.dtype == invstd.dtype == acc
    want = oracle(x, residual, weight, bias)
    close(out, want[0], dtype)
    close(mean, want[1], acc)
    close(invstd, want[2], acc)
    for a, b, t in zip(
        (out, mean, invstd), batch_norm_add_relu_reference(x, residual, weight, bias, 1e-5), (dtype, acc, acc)
    ):
        close(a, b, t)
    # torch rounds the normalised value to the input dtype before the sum: two roundings.
    peer = torch_block(x, residual, weight, bias)
    close(out, peer, dtype, scale=1e2 if dtype == torch.float32 else 2.0)


@needs_compiled
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", [(2, 6), (1000, 128), (3000, 37)], ids=str)
def test_statistics_are_batch_norm_relus_and_a_zero_residual_gives_its_output(shape, dtype):
    """The statistics are those of the input alone, from the same kernel: bit for bit
    batch_norm_relu's. With a zero residual the output is batch_norm_relu's too (adding 0
    changes no value), and a residual moves the output exactly where it moves the sum."""
    x, residual, weight, bias = make_inputs(*shape, dtype, seed=1)
    plain = pillar_ext.batch_norm_relu(x, weight, bias)
    zero = pillar_ext.batch_norm_add_relu(x, torch.zeros_like(x), weight, bias)
    for a, b in zip(zero, plain):
        assert_equal(a, b)
    added = pillar_ext.batch_norm_add_relu(x, residual, weight, bias)
    assert_equal(added[1], plain[1])
    assert_equal(added[2], plain[2])
    assert not torch.equal(added[0], plain[0])


@needs_compiled
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", [(2, 6), (3, 37), (1000, 128), (20000, 37)], ids=str)
def test_backward_op_matches_reference_and_oracle(shape, dtype):
    n, c = shape
    x, residual, weight, bias = make_inputs(n, c, dtype, seed=2 + n)
    out, mean, invstd = torch.ops.pillar_ext.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    grad_out = torch.randn(n, c, generator=torch.Generator().manual_seed(3)).to(dtype)
    got = torch.ops.pillar_ext.batch_norm_add_relu_backward(grad_out, out, x, weight, bias, mean, invstd)
    ref = batch_norm_add_relu_backward_reference(grad_out, out, x, weight, bias, mean, invstd)
    assert [t.dtype for t in got] == [dtype, dtype, mean.dtype, mean.dtype]
    # grad_residual is grad_out where out > 0, else 0: exact.
    assert_equal(got[1], torch.where(out > 0, grad_out, torch.zeros_like(grad_out)))
    assert_equal(got[1], ref[1])
    scale = max(1.0, float(ref[2].abs().max()), float(ref[3].abs().max()))
    close(got[0], ref[0], dtype, scale=2.0)
    acc = accumulation_dtype(dtype)
    close(got[2], ref[2], acc, scale=scale)
    close(got[3], ref[3], acc, scale=scale)
    # The float64 oracle of the same formula and mask.
    g = torch.where(out > 0, grad_out.double(), 0.0)
    xhat = (x.double() - mean.double()) * invstd.double()
    gb, gw = g.sum(0), (g * xhat).sum(0)
    gi = (weight * invstd).double() * (g - gb / n - xhat * gw / n)
    close(got[0], gi, dtype, scale=2.0)
    close(got[3], gb, acc, scale=scale)
    close(got[2], gw, acc, scale=scale)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("shape", [(3, 6), (500, 37), (2000, 128)], ids=str)
def test_autograd_matches_torch(shape, dtype, device):
    x, residual, weight, bias = make_inputs(*shape, dtype, device, seed=4)
    leaves = [t.clone().requires_grad_() for t in (x, residual, weight, bias)]
    out, mean, invstd = pillar_ext.batch_norm_add_relu(*leaves)
    assert not mean.requires_grad and not invstd.requires_grad
    grad_out = torch.randn_like(out)
    out.backward(grad_out)
    peers = [t.clone().requires_grad_() for t in (x, residual, weight, bias)]
    torch_block(*peers).backward(grad_out)
    scale = max(1.0, float(peers[2].grad.abs().max()), float(peers[3].grad.abs().max()))
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    for leaf, peer in zip(leaves, peers):
        torch.testing.assert_close(leaf.grad, peer.grad, rtol=tol, atol=tol * scale)


@needs_compiled
def test_gradcheck_float64_and_frozen_arguments():
    x, residual, weight, bias = (t.requires_grad_() for t in make_inputs(20, 5, torch.float64, seed=5))
    assert torch.autograd.gradcheck(lambda *a: pillar_ext.batch_norm_add_relu(*a)[0], (x, residual, weight, bias))
    frozen_residual = residual.detach()
    out, _, _ = pillar_ext.batch_norm_add_relu(x, frozen_residual, weight.detach(), bias)
    x.grad = bias.grad = None
    out.sum().backward()
    assert x.grad is not None and bias.grad is not None and frozen_residual.grad is None


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_opcheck(dtype, device):
    x, residual, weight, bias = make_inputs(40, 16, dtype, device, seed=6)
    args = tuple(t.clone().requires_grad_() for t in (x, residual, weight, bias)) + (1e-5,)
    torch.library.opcheck(torch.ops.pillar_ext.batch_norm_add_relu.default, args)
    out, mean, invstd = torch.ops.pillar_ext.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    grad_out = torch.randn(40, 16).to(dtype).to(device)
    torch.library.opcheck(
        torch.ops.pillar_ext.batch_norm_add_relu_backward.default, (grad_out, out, x, weight, bias, mean, invstd)
    )


@needs_compiled
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_misaligned_and_non_contiguous_inputs(dtype):
    """A residual or input one element into a larger buffer (rows not 16-byte aligned: the
    CUDA kernels' scalar path) and a transposed residual (copied by the wrapper) give the
    aligned tensors' result, bit for bit on the CPU."""
    n, c = 1000, 128
    x, residual, weight, bias = make_inputs(n, c, dtype, seed=7)

    def shifted(t):
        buffer = torch.empty(n * c + 1, dtype=dtype)
        buffer[1:] = t.flatten()
        return buffer[1:].view(n, c)

    want = pillar_ext.batch_norm_add_relu(x, residual, weight, bias)
    for a, r in ((shifted(x), residual), (x, shifted(residual)), (x, residual.t().contiguous().t())):
        for got, expected in zip(pillar_ext.batch_norm_add_relu(a, r, weight, bias), want):
            assert torch.equal(got, expected)


@pytest.mark.parametrize("device", DEVICES)
def test_nan_in_a_residual_channel_stays_in_that_channel(device):
    x, residual, weight, bias = make_inputs(50, 4, torch.float32, device, seed=8)
    residual[7, 2] = float("nan")
    out, mean, invstd = pillar_ext.batch_norm_add_relu(x, residual, weight, bias)
    assert torch.isnan(out[7, 2]) and torch.isfinite(mean).all() and torch.isfinite(invstd).all()
    assert torch.isnan(out).sum() == 1
    assert torch.equal(torch.isnan(out), torch.isnan(torch_block(x, residual, weight, bias)))


@needs_compiled
def test_zero_channels():
    x = torch.empty(5, 0)
    out, mean, invstd = pillar_ext.batch_norm_add_relu(x, x, torch.empty(0), torch.empty(0))
    assert out.shape == (5, 0) and mean.shape == invstd.shape == (0,)
    grads = torch.ops.pillar_ext.batch_norm_add_relu_backward(x, out, x, torch.empty(0), torch.empty(0), mean, invstd)
    assert [tuple(t.shape) for t in grads] == [(5, 0), (5, 0), (0,), (0,)]


def test_reference_fallback_path(monkeypatch):
    x, residual, weight, bias = make_inputs(300, 6, torch.float32, seed=9)
    expected = batch_norm_add_relu_reference(x, residual, weight, bias, 1e-5)
    monkeypatch.setattr(bn_module, "use_compiled", lambda *a: False)
    leaves = [t.clone().requires_grad_() for t in (x, residual)]
    got = pillar_ext.batch_norm_add_relu(*leaves, weight, bias)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a.detach(), b)
    got[0].sum().backward()
    assert leaves[0].grad.shape == leaves[1].grad.shape == (300, 6)


@pytest.mark.slow
@needs_compiled
def test_torch_compile_fullgraph_forward_and_backward():
    x, residual, weight, bias = make_inputs(300, 24, torch.float32, seed=10)

    def block(inp, res, w, b):
        out, mean, invstd = pillar_ext.batch_norm_add_relu(inp, res * 0.5, w, b, eps=1e-3)
        return out * 2 + mean, invstd

    compiled = torch.compile(block, fullgraph=True)
    results = []
    for fn in (compiled, block):
        leaves = [t.clone().requires_grad_() for t in (x, residual, weight, bias)]
        y, invstd = fn(*leaves)
        (y * y).sum().backward()
        results.append((y.detach(), invstd, *(t.grad for t in leaves)))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


_X = torch.randn(10, 4)
_W = torch.ones(4)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pillar_ext.batch_norm_add_relu(_X, [[1.0]], _W, _W), "residual must be a torch.Tensor"),
        (lambda: pillar_ext.batch_norm_add_relu(_X, torch.randn(10, 3), _W, _W), "residual must have the shape"),
        (lambda: pillar_ext.batch_norm_add_relu(_X, torch.randn(40), _W, _W), "residual must have 2 dim"),
        (lambda: pillar_ext.batch_norm_add_relu(_X, _X.double(), _W, _W), "residual must have dtype"),
        (lambda: pillar_ext.batch_norm_add_relu(_X[:1], _X[:1], _W, _W), "at least 2 rows"),
        (lambda: pillar_ext.batch_norm_add_relu(_X, _X, torch.ones(5), _W), r"weight must have shape \[C\] = \[4\]"),
        (lambda: pillar_ext.batch_norm_add_relu(_X, _X, _W, _W, eps=float("nan")), "eps"),
    ],
)
def test_bad_arguments_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@needs_compiled
def test_cpu_kernel_checks_its_arguments():
    op = torch.ops.pillar_ext
    with pytest.raises(RuntimeError, match="batch_norm_add_relu: residual must have the shape of input"):
        op.batch_norm_add_relu(_X, torch.randn(10, 3), _W, _W, 1e-5)
    with pytest.raises(RuntimeError, match="residual must have the dtype of input"):
        op.batch_norm_add_relu(_X, _X.double(), _W, _W, 1e-5)
    out, mean, invstd = op.batch_norm_add_relu(_X, _X, _W, _W, 1e-5)
    with pytest.raises(RuntimeError, match="batch_norm_add_relu_backward: out must have the shape of input"):
        op.batch_norm_add_relu_backward(_X, out[:, :2], _X, _W, _W, mean, invstd)
    with pytest.raises(RuntimeError, match="grad_out must have the dtype of input"):
        op.batch_norm_add_relu_backward(_X.double(), out, _X, _W, _W, mean, invstd)
    with pytest.raises(RuntimeError, match="invstd must be Float"):
        op.batch_norm_add_relu_backward(_X, out, _X, _W, _W, mean, invstd.double())


# CUDA, against the CPU kernel (and so, through the tests above, the reference and torch).


def _shifted_cuda(t: torch.Tensor, offset: int) -> torch.Tensor:
    """``t`` on the GPU, ``offset`` elements into a buffer (rows misaligned for offset > 0)."""
    if not offset:
        return t.cuda()
    buffer = torch.empty(t.numel() + offset, dtype=t.dtype, device="cuda")
    buffer[offset:] = t.flatten().cuda()
    return buffer[offset:].view(t.shape)


@pytest.mark.cuda
@needs_compiled
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize(
    "shape, offset",
    [
        ((2, 6), 0),
        ((1000, 128), 0),  # vector path
        ((1000, 128), 1),  # rows misaligned: scalar path
        ((70000, 37), 0),
        ((70000, 128), 0),
        ((3000, 1030), 0),  # many channel groups (grid.y)
    ],
    ids=str,
)
def test_cuda_matches_cpu(dtype, shape, offset):
    """Forward within rounding of the CPU kernel; the backward on both given the CPU's
    statistics and output (so that both take the same mask): grad_residual bit for bit,
    grad_input within rounding, the sums within the accumulation dtype's rounding."""
    n, c = shape
    x, residual, weight, bias = make_inputs(n, c, dtype, seed=n + c + offset)
    grad_out = torch.randn(n, c, generator=torch.Generator().manual_seed(11)).to(dtype)
    acc = accumulation_dtype(dtype)
    cpu = torch.ops.pillar_ext.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    gx, gr = _shifted_cuda(x, offset), _shifted_cuda(residual, offset)
    if offset:
        assert gx.data_ptr() % 16 != 0 and gr.data_ptr() % 16 != 0
    gpu = pillar_ext.batch_norm_add_relu(gx, gr, weight.cuda(), bias.cuda())
    close(gpu[0], cpu[0], dtype)
    close(gpu[1], cpu[1], acc)
    close(gpu[2], cpu[2], acc)
    out, mean, invstd = cpu
    cg = torch.ops.pillar_ext.batch_norm_add_relu_backward(grad_out, out, x, weight, bias, mean, invstd)
    gg = torch.ops.pillar_ext.batch_norm_add_relu_backward(
        _shifted_cuda(grad_out, offset),
        _shifted_cuda(out, offset),
        gx,
        weight.cuda(),
        bias.cuda(),
        mean.cuda(),
        invstd.cuda(),
    )
    assert_equal(gg[1].cpu(), cg[1])
    close(gg[0], cg[0], dtype, scale=2.0)
    scale = max(1.0, float(cg[2].abs().max()), float(cg[3].abs().max()))
    close(gg[2], cg[2], acc, scale=scale)
    close(gg[3], cg[3], acc, scale=scale)


@pytest.mark.cuda
@needs_compiled
def test_cuda_autograd_at_canvas_scale_and_graph_capture():
    """A basic block's bf16 canvas rows ([2 * 256 * 256, 128]) against torch's batch norm,
    add and ReLU; then a captured CUDA graph replayed on new data, equal to a fresh call
    (deterministic: no atomics)."""
    x, residual, weight, bias = make_inputs(2 * 256 * 256, 128, torch.bfloat16, "cuda", seed=12)
    leaves = [t.clone().requires_grad_() for t in (x, residual, weight, bias)]
    out, _, _ = pillar_ext.batch_norm_add_relu(*leaves)
    grad_out = torch.randn_like(out)
    out.backward(grad_out)
    peers = [t.clone().requires_grad_() for t in (x, residual, weight, bias)]
    torch_block(*peers).backward(grad_out)
    close(out, torch_block(x, residual, weight, bias), torch.bfloat16, scale=2.0)
    # torch's bf16 block rounds twice and its ReLU mask can differ where the sum is near 0:
    # the gradients agree to bf16 rounding but for those few elements.
    for leaf, peer in zip(leaves[:2], peers[:2]):
        differs = ~torch.isclose(leaf.grad.float(), peer.grad.float(), rtol=3.2e-2, atol=3.2e-2)
        assert differs.float().mean() < 1e-3
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = torch.ops.pillar_ext.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    x.copy_(make_inputs(2 * 256 * 256, 128, torch.bfloat16, "cuda", seed=13)[0])
    graph.replay()
    expected = torch.ops.pillar_ext.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    for a, b in zip(captured, expected):
        assert torch.equal(a, b)


@pytest.mark.cuda
def test_cuda_device_mismatch_is_reported():
    with pytest.raises(ValueError, match="residual on cpu"):
        pillar_ext.batch_norm_add_relu(
            torch.ones(4, 3, device="cuda"),
            torch.ones(4, 3),
            torch.ones(3, device="cuda"),
            torch.zeros(3, device="cuda"),
        )
