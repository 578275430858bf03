"""The batch-norm CUDA kernels (batch_norm_relu, batch_norm_relu_cat, batch_norm_add_relu and
their backwards), run on the CPU by tools/emulate_cuda.py's host emulation, against the CPU
kernels: their indexing, reductions and launch code checked on a machine without a GPU (what
that proves and does not: the tool's docstring). And the emulation's own check: a kernel
broken on purpose must fail the comparison."""

from __future__ import annotations

import itertools
import shutil

import pytest
import torch

from pillar_ext import _loader
from pillar_ext.reference.batch_norm_relu import accumulation_dtype

from ..tools import load_tool

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not _loader.LOADED, reason="pillar_ext._C is not built (the CPU kernels are the comparison)"),
    pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler to build the emulation"),
]
emulate_cuda = load_tool("emulate_cuda")
TOL = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2, torch.float32: 1e-5, torch.float64: 1e-10}
CPU = torch.ops.pillar_ext


@pytest.fixture(scope="module")
def emulated(tmp_path_factory):
    emulate_cuda.build(build_dir=tmp_path_factory.mktemp("emulated"))
    return torch.ops.pillar_emu


def make_inputs(n, c, dtype, seed, offset=0):
    """x (offsets and spreads per channel), a residual and grad_out, weight and bias; with
    ``offset`` the [n, c] tensors start that many elements into a buffer (rows not 16-byte
    aligned: the scalar path)."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    loc = torch.randn(c, generator=g, dtype=f64) * 3
    spread = torch.rand(c, generator=g, dtype=f64) + 0.5
    tensors = [
        torch.randn(n, c, generator=g, dtype=f64) * spread + loc,
        torch.randn(n, c, generator=g, dtype=f64) * 0.8,
        torch.randn(n, c, generator=g, dtype=f64),
    ]
    if offset:
        shifted = []
        for t in tensors:
            buffer = torch.empty(n * c + offset, dtype=dtype)
            buffer[offset:] = t.flatten().to(dtype)
            shifted.append(buffer[offset:].view(n, c))
        tensors = shifted
    x, residual, grad_out = (t.to(dtype) for t in tensors)
    acc = accumulation_dtype(dtype)
    weight = (torch.randn(c, generator=g, dtype=f64) + 0.5).to(acc)
    bias = (torch.randn(c, generator=g, dtype=f64) * 0.5).to(acc)
    return x, residual, grad_out, weight, bias


def close(actual, expected, dtype, scale=1.0):
    tol = TOL[dtype]
    torch.testing.assert_close(actual.double(), expected.double(), rtol=tol, atol=tol * scale)


def check_single_and_add(ops, n, c, dtype, offset):
    """batch_norm_relu and batch_norm_add_relu, forward and backward, on ``ops`` against the
    CPU kernels; the backwards given the CPU's statistics and output, so the masks agree."""
    x, residual, grad_out, weight, bias = make_inputs(n, c, dtype, n + c + offset, offset)
    acc = accumulation_dtype(dtype)
    want = CPU.batch_norm_relu(x, weight, bias, 1e-5)
    got = ops.batch_norm_relu(x, weight, bias, 1e-5)
    for a, b, t in zip(got, want, (dtype, acc, acc)):
        close(a, b, t)
    _, mean, invstd = want
    want_grads = CPU.batch_norm_relu_backward(grad_out, x, weight, bias, mean, invstd)
    got_grads = ops.batch_norm_relu_backward(grad_out, x, weight, bias, mean, invstd)
    scale = max(1.0, float(want_grads[1].abs().max()), float(want_grads[2].abs().max()))
    close(got_grads[0], want_grads[0], dtype, 2.0)
    close(got_grads[1], want_grads[1], acc, scale)
    close(got_grads[2], want_grads[2], acc, scale)

    want = CPU.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    got = ops.batch_norm_add_relu(x, residual, weight, bias, 1e-5)
    for a, b, t in zip(got, want, (dtype, acc, acc)):
        close(a, b, t)
    out, mean, invstd = want
    want_grads = CPU.batch_norm_add_relu_backward(grad_out, out, x, weight, bias, mean, invstd)
    got_grads = ops.batch_norm_add_relu_backward(grad_out, out, x, weight, bias, mean, invstd)
    assert torch.equal(got_grads[1], want_grads[1]), "grad_residual is grad_out under the mask: exact"
    scale = max(1.0, float(want_grads[2].abs().max()), float(want_grads[3].abs().max()))
    close(got_grads[0], want_grads[0], dtype, 2.0)
    close(got_grads[2], want_grads[2], acc, scale)
    close(got_grads[3], want_grads[3], acc, scale)


@pytest.mark.parametrize(
    "n, c, dtype, offset",
    [
        (n, c, dtype, offset)
        for (n, c), dtype, offset in itertools.product(
            [(2, 6), (1000, 128), (3000, 37), (777, 1)],
            [torch.float32, torch.bfloat16, torch.float16, torch.float64],
            [0, 1],
        )
    ]
    # Several channel groups (grid.y): 384 channels of the scalar path, 1030 of the vector one.
    + [(3, 384, dtype, offset) for dtype in (torch.float32, torch.bfloat16) for offset in (0, 1)]
    + [(2500, 1030, torch.bfloat16, 0)],
    ids=str,
)
def test_single_and_residual_kernels_match_the_cpu(emulated, n, c, dtype, offset):
    check_single_and_add(emulated, n, c, dtype, offset)


@pytest.mark.parametrize("widths", [(128, 128, 128), (3, 5, 4), (0, 6), (8, 37, 16)], ids=str)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_concatenating_kernels_match_the_cpu_and_the_single_op(emulated, widths, dtype):
    """batch_norm_relu_cat's segments: the CPU's result, and where every width keeps the
    vector path, bit for bit the single op's result per input (the same kernels)."""
    n = 1500
    inputs = [make_inputs(n, c, dtype, 7 + c)[0] for c in widths]
    total = sum(widths)
    g = torch.Generator().manual_seed(1)
    weight = torch.randn(total, generator=g) + 0.5
    bias = torch.randn(total, generator=g) * 0.5
    grad_out = torch.randn(n, total, generator=g).to(dtype)
    want = CPU.batch_norm_relu_cat(inputs, weight, bias, 1e-5)
    got = emulated.batch_norm_relu_cat(inputs, weight, bias, 1e-5)
    for a, b, t in zip(got, want, (dtype, torch.float32, torch.float32)):
        close(a, b, t)
    vec = 16 // torch.tensor([], dtype=dtype).element_size()
    if all(c % vec == 0 for c in widths):
        parts, start = [], 0
        for x in inputs:
            end = start + x.shape[1]
            parts.append(emulated.batch_norm_relu(x, weight[start:end].clone(), bias[start:end].clone(), 1e-5)[0])
            start = end
        assert torch.equal(got[0], torch.cat(parts, 1))
    _, mean, invstd = want
    want_grads = CPU.batch_norm_relu_cat_backward(grad_out, inputs, weight, bias, mean, invstd)
    got_grads = emulated.batch_norm_relu_cat_backward(grad_out, inputs, weight, bias, mean, invstd)
    for a, b in zip(got_grads[0], want_grads[0]):
        close(a, b, dtype, 2.0)
    scale = max(1.0, float(want_grads[1].abs().max()), float(want_grads[2].abs().max()))
    close(got_grads[1], want_grads[1], torch.float32, scale)
    close(got_grads[2], want_grads[2], torch.float32, scale)


def test_a_kernel_broken_on_purpose_fails_the_comparison(tmp_path):
    """The emulation has teeth: the apply kernel's stores given the input's row stride
    instead of the output's (a bug that only batch_norm_relu_cat's segments can show), and
    the residual dropped from the pre-activation, each make the comparison fail."""
    source = emulate_cuda.SOURCE.read_text()
    broken = source.replace("out + row * out_ld + c0", "out + row * channels + c0")
    broken = broken.replace("pre = bn_add(pre, static_cast<acc_t>(pr[u].v[j]))", "pre = pre")
    assert broken.count("row * channels") > source.count("row * channels") and "pr[u].v[j]))" not in broken
    path = tmp_path / "csrc" / "cuda" / "batch_norm_relu.cu"
    path.parent.mkdir(parents=True)
    path.write_text(broken)
    # Its own namespace: a namespace is registered once per process.
    emulate_cuda.build(path, build_dir=tmp_path / "build", namespace="pillar_emu_broken")
    ops = torch.ops.pillar_emu_broken
    with pytest.raises(AssertionError):
        check_single_and_add(ops, 1000, 128, torch.float32, 0)
    inputs = [make_inputs(300, c, torch.float32, c)[0] for c in (8, 8)]
    weight, bias = torch.ones(16), torch.zeros(16)
    assert not torch.allclose(
        ops.batch_norm_relu_cat(inputs, weight, bias, 1e-5)[0], CPU.batch_norm_relu_cat(inputs, weight, bias, 1e-5)[0]
    )
