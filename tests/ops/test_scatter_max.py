"""scatter_max: the compiled kernels against the reference and a plain loop, edge cases,
gradients, registration (opcheck), torch.compile, autocast and argument errors."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import pillar_ext
from pillar_ext import _loader
from pillar_ext.reference import (
    scatter_max_reference,
    scatter_max_values_reference,
    scatter_max_winners_backward_reference,
    scatter_max_winners_reference,
)

scatter_max_module = importlib.import_module("pillar_ext.ops.scatter_max")

DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]
needs_compiled = pytest.mark.skipif(not _loader.LOADED, reason="pillar_ext._C is not built")


def loop_scatter_max(src: torch.Tensor, index: torch.Tensor, num_segments: int):
    """The definition, one element at a time (small inputs only): the maximum, NaN above
    everything, ties and NaNs to the lowest row; 0 and -1 for empty segments."""
    src64, index = src.double().cpu(), index.long().cpu()
    c = src.shape[1]
    out = torch.zeros(num_segments, c, dtype=torch.float64)
    argmax = torch.full((num_segments, c), -1, dtype=torch.int64)
    for i in range(src.shape[0]):
        s = int(index[i])
        if s < 0:
            continue
        for j in range(c):
            v, a = float(src64[i, j]), int(argmax[s, j])
            best = float(out[s, j])
            if a < 0 or (v > best) or (v != v and best == best):
                out[s, j], argmax[s, j] = v, i
    return out.to(src.dtype), argmax


def exact_values(n: int, c: int, dtype, levels: int = 5) -> torch.Tensor:
    """Values on a coarse lattice (exact in every dtype) so that ties are common."""
    return (torch.randint(-levels, levels + 1, (n, c)).to(torch.float64) / 4).to(dtype)


@dataclass
class Case:
    name: str
    build: Callable[[torch.dtype], tuple[torch.Tensor, torch.Tensor, int]]


def _nan_case(dtype):
    src = exact_values(12, 3, dtype)
    src[[2, 5, 7], [0, 0, 1]] = float("nan")
    index = torch.tensor([0, 0, 0, 1, 1, 0, 2, 1, 2, -1, 2, 1])
    return src, index, 3


def _inf_case(dtype):
    src = torch.full((6, 2), float("-inf"), dtype=dtype)
    src[4, 1] = 1.0
    src[5, 0] = float("inf")
    index = torch.tensor([1, 1, 0, 1, 0, 2])
    return src, index, 3


def _signed_zero_case(dtype):
    src = torch.tensor([[-0.0], [0.0], [-0.0], [0.0]], dtype=dtype)
    index = torch.tensor([0, 0, 1, 1])
    return src, index, 2


def _noncontig_src_case(dtype):
    wide = exact_values(40, 10, dtype)
    return wide[:, ::3], torch.randint(-1, 7, (40,)), 7  # column stride 3


def _transposed_src_case(dtype):
    return exact_values(6, 30, dtype).t(), torch.randint(0, 5, (30,)), 5


def _noncontig_index_case(dtype):
    return exact_values(25, 4, dtype), torch.randint(-1, 6, (50,))[::2], 6


CASES = [
    Case("random", lambda d: (exact_values(200, 8, d), torch.randint(-1, 30, (200,)), 30)),
    Case("empty input", lambda d: (torch.empty(0, 5, dtype=d), torch.empty(0, dtype=torch.long), 4)),
    Case("no segments", lambda d: (torch.empty(0, 3, dtype=d), torch.empty(0, dtype=torch.long), 0)),
    Case("all skipped", lambda d: (exact_values(9, 3, d), torch.full((9,), -1), 5)),
    Case("one segment", lambda d: (exact_values(50, 6, d), torch.full((50,), 3), 4)),
    Case("all tied", lambda d: (torch.ones(20, 4, dtype=d), torch.randint(0, 3, (20,)), 3)),
    Case("-inf and inf", _inf_case),
    Case("NaN", _nan_case),
    Case("signed zeros", _signed_zero_case),
    Case("C = 1", lambda d: (exact_values(60, 1, d), torch.randint(-1, 9, (60,)), 9)),
    Case("C = 3", lambda d: (exact_values(60, 3, d), torch.randint(-1, 9, (60,)), 9)),
    Case("C = 130", lambda d: (exact_values(30, 130, d), torch.randint(-1, 4, (30,)), 4)),
    Case("int32 index", lambda d: (exact_values(40, 5, d), torch.randint(-1, 8, (40,), dtype=torch.int32), 8)),
    Case("non-contiguous src", _noncontig_src_case),
    Case("transposed src", _transposed_src_case),
    Case("non-contiguous index", _noncontig_index_case),
]


def assert_same(actual, expected):
    out, argmax = actual
    want_out, want_argmax = expected
    assert argmax.dtype == torch.int64
    torch.testing.assert_close(argmax.cpu(), want_argmax.cpu(), rtol=0, atol=0)
    torch.testing.assert_close(out.cpu(), want_out.cpu(), rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_matches_loop_and_reference(case, dtype, device):
    src, index, segments = case.build(dtype)
    expected = loop_scatter_max(src, index, segments)
    # The reference is the fallback: it must meet the definition too.
    assert_same(scatter_max_reference(src, index.long(), segments), expected)
    result = pillar_ext.scatter_max(src.to(device), index.to(device), segments)
    assert result[0].dtype == dtype and result[0].device.type == device
    assert result[0].shape == (segments, src.shape[1])
    assert_same(result, expected)
    if device == "cuda" and _loader.LOADED:
        # Same bits as the CPU kernel, ties included.
        assert_same(result, torch.ops.pillar_ext.scatter_max(src, index, segments))


def test_documented_values():
    src = torch.tensor([[1.0, 5.0], [3.0, 5.0], [2.0, float("nan")], [9.0, 0.0]])
    index = torch.tensor([0, 0, 0, -1])
    out, argmax = pillar_ext.scatter_max(src, index, 2)
    assert out[0, 0] == 3.0 and argmax[0, 0] == 1
    assert torch.isnan(out[0, 1]) and argmax[0, 1] == 2  # NaN wins over the tied 5s
    assert out[1].tolist() == [0.0, 0.0] and argmax[1].tolist() == [-1, -1]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_gradient_goes_to_argmax_only(dtype, device):
    src = exact_values(80, 6, dtype).to(device)
    index = torch.randint(-1, 12, (80,), device=device)
    grad = exact_values(12, 6, dtype).to(device)
    leaf = src.clone().requires_grad_()
    out, argmax = pillar_ext.scatter_max(leaf, index, 12)
    out.backward(grad)
    ref_leaf = src.clone().requires_grad_()
    ref_out, _ = scatter_max_reference(ref_leaf, index, 12)
    ref_out.backward(grad)
    torch.testing.assert_close(leaf.grad, ref_leaf.grad, rtol=0, atol=0)
    # Every output gradient lands on exactly one row (or nowhere, for empty segments).
    filled = argmax >= 0
    assert torch.equal(leaf.grad.double().sum(0), (grad.double() * filled).sum(0))


class DispatchLog(TorchDispatchMode):
    """Records (op, dtype, shape) of every tensor the ops run under it return."""

    def __init__(self):
        super().__init__()
        self.made: list[tuple[str, torch.dtype, tuple[int, ...]]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else [out]:
            if isinstance(t, torch.Tensor):
                self.made.append((str(func), t.dtype, tuple(t.shape)))
        return out


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
def test_backward_makes_no_gradient_for_argmax(device):
    # argmax takes no gradient; a zero tensor materialised for it would be an int64 fill of
    # segments x channels (a whole canvas) in every training step.
    leaf = exact_values(30, 4, torch.float32).to(device).requires_grad_()
    out, _ = pillar_ext.scatter_max(leaf, torch.randint(-1, 500, (30,), device=device), 500)
    loss = out.sum()
    with DispatchLog() as log:
        loss.backward()
    assert [m for m in log.made if m[1] == torch.int64] == [], log.made
    assert any("scatter_max_backward" in m[0] for m in log.made), log.made


@pytest.mark.parametrize("device", DEVICES)
def test_gradcheck_float64(device):
    # Distinct values: no ties, so the maximum is differentiable at the test point.
    n, c, segments = 14, 3, 5
    src = torch.randperm(n * c, dtype=torch.float64).view(n, c).to(device).requires_grad_()
    index = torch.randint(-1, segments, (n,), device=device)
    assert torch.autograd.gradcheck(lambda s: pillar_ext.scatter_max(s, index, segments)[0], (src,))


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64], ids=str)
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32], ids=str)
def test_opcheck(dtype, index_dtype, device):
    src = exact_values(30, 5, dtype).to(device).requires_grad_()
    index = torch.randint(-1, 7, (30,), dtype=index_dtype, device=device)
    torch.library.opcheck(torch.ops.pillar_ext.scatter_max.default, (src, index, 7))
    _, argmax = torch.ops.pillar_ext.scatter_max(src.detach(), index, 7)
    grad_out = exact_values(7, 5, dtype).to(device)
    torch.library.opcheck(torch.ops.pillar_ext.scatter_max_backward.default, (grad_out, argmax, index))


@pytest.mark.slow
@needs_compiled
def test_torch_compile_fullgraph_compiled_kernels():
    src = exact_values(64, 8, torch.float32).requires_grad_()
    index = torch.randint(-1, 10, (64,))

    @torch.compile(fullgraph=True)
    def pool(s, i):
        out, argmax = pillar_ext.scatter_max(s, i, 10)
        return out * 2, argmax

    out, argmax = pool(src, index)
    want_out, want_argmax = loop_scatter_max(src.detach(), index, 10)
    assert torch.equal(argmax, want_argmax) and torch.equal(out, want_out * 2)
    out.sum().backward()
    ref = src.detach().clone().requires_grad_()
    (scatter_max_reference(ref, index, 10)[0] * 2).sum().backward()
    assert torch.equal(src.grad, ref.grad)


@pytest.mark.slow
def test_torch_compile_fullgraph_reference():
    src = exact_values(64, 8, torch.float32)
    index = torch.randint(-1, 10, (64,))
    compiled = torch.compile(scatter_max_reference, fullgraph=True)
    assert_same(compiled(src, index, 10), loop_scatter_max(src, index, 10))


@pytest.mark.slow
def test_torch_compile_fullgraph_fallback_path():
    # The public function with the compiled library switched off, in a fresh interpreter.
    code = (
        "import torch, pillar_ext\n"
        "assert not pillar_ext.has_compiled_ops()\n"
        "src = torch.randn(50, 4, requires_grad=True); idx = torch.randint(-1, 6, (50,))\n"
        "f = torch.compile(lambda s, i: pillar_ext.scatter_max(s, i, 6), fullgraph=True)\n"
        "out, arg = f(src, idx)\n"
        "want, want_arg = pillar_ext.reference.scatter_max_reference(src, idx, 6)\n"
        "assert torch.equal(arg, want_arg) and torch.equal(out, want)\n"
        "out.sum().backward(); assert src.grad.sum() == (arg >= 0).sum()\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PILLAR_EXT_FORCE_REFERENCE": "1"}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-3000:]


def test_autocast_keeps_half_precision_features():
    points = torch.randn(40, 6)
    layer = torch.nn.Linear(6, 16)
    index = torch.randint(-1, 9, (40,))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        feats = layer(points)
        out, argmax = pillar_ext.scatter_max(feats, index, 9)
    assert feats.dtype == out.dtype == torch.bfloat16
    assert_same((out, argmax), loop_scatter_max(feats.detach(), index, 9))
    out.float().sum().backward()
    assert layer.weight.grad is not None and torch.isfinite(layer.weight.grad).all()


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pillar_ext.scatter_max(torch.ones(4), torch.zeros(4, dtype=torch.long), 2), "src"),
        (
            lambda: pillar_ext.scatter_max(torch.ones(4, 2, dtype=torch.int32), torch.zeros(4, dtype=torch.long), 2),
            "src",
        ),
        (lambda: pillar_ext.scatter_max(torch.ones(4, 2), torch.zeros(4), 2), "index"),
        (lambda: pillar_ext.scatter_max(torch.ones(4, 2), torch.zeros(4, 1, dtype=torch.long), 2), "index"),
        (lambda: pillar_ext.scatter_max(torch.ones(4, 2), torch.zeros(3, dtype=torch.long), 2), "index"),
        (lambda: pillar_ext.scatter_max(torch.ones(4, 2), torch.zeros(4, dtype=torch.long), -1), "num_segments"),
        (
            lambda: pillar_ext.scatter_max(torch.ones(4, 2), torch.tensor([0, 1, 2, 1]), 2),
            "index must be < num_segments",
        ),
        (lambda: pillar_ext.scatter_max([[1.0]], torch.zeros(1, dtype=torch.long), 2), "src"),
    ],
)
def test_bad_arguments_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@needs_compiled
def test_cpu_kernel_checks_its_arguments():
    op = torch.ops.pillar_ext
    with pytest.raises(RuntimeError, match="src must be 2-D"):
        op.scatter_max(torch.ones(3), torch.tensor([0, 1, 1]), 3)
    with pytest.raises(RuntimeError, match="index must be int64 or int32"):
        op.scatter_max(torch.ones(3, 2), torch.tensor([0.0, 1.0, 1.0]), 3)
    with pytest.raises(RuntimeError, match="argmax must have the shape of grad_out"):
        op.scatter_max_backward(torch.ones(3, 2), torch.zeros(3, 1, dtype=torch.long), torch.tensor([0, 1]))


@pytest.mark.parametrize("implementation", ["compiled", "reference"])
def test_unchecked_out_of_range_rows_are_skipped_as_documented(implementation, monkeypatch):
    # check_index=False: a row with index >= num_segments is skipped like a negative one, in
    # the CPU kernel as in the CUDA kernels and the reference (it used to raise on the CPU
    # and, in the reference, be dropped at S but raise above it).
    if implementation == "compiled" and not pillar_ext.has_compiled_ops():
        pytest.skip("compiled library not loaded")
    if implementation == "reference":
        monkeypatch.setattr(scatter_max_module, "use_compiled", lambda *a: False)
    src = exact_values(30, 4, torch.float32).requires_grad_()
    index = torch.randint(-1, 8, (30,))
    index[[3, 11, 12]] = torch.tensor([8, 9, 1000])
    out, argmax = pillar_ext.scatter_max(src, index, 8, check_index=False)
    kept = torch.where(index < 8, index, torch.full_like(index, -1))
    assert_same((out.detach(), argmax), loop_scatter_max(src.detach(), kept, 8))
    out.sum().backward()
    assert torch.all(src.grad[[3, 11, 12]] == 0)
    with pytest.raises(ValueError, match=r"index must be < num_segments \(8\), found 1000"):
        pillar_ext.scatter_max(src, index, 8)


@pytest.mark.cuda
def test_cuda_kernel_skips_out_of_range_rows():
    src = exact_values(30, 4, torch.float32)
    index = torch.randint(-1, 8, (30,))
    index[[3, 11]] = torch.tensor([8, 1000])
    out, argmax = pillar_ext.scatter_max(src.cuda(), index.cuda(), 8, check_index=False)
    kept = torch.where(index < 8, index, torch.full_like(index, -1))
    assert_same((out, argmax), loop_scatter_max(src, kept, 8))


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_cuda_matches_cpu_at_scale(dtype):
    # Many rows per segment, heavy ties and some NaN: the atomic pass must still pick the
    # lowest row, bit for bit as the CPU kernel does.
    n, c, segments = 300_000, 37, 5_000
    src = exact_values(n, c, dtype, levels=3)
    src[torch.rand(n, c) < 1e-4] = float("nan")
    index = torch.randint(-1, segments, (n,))
    cpu = pillar_ext.scatter_max(src, index, segments)
    cuda = pillar_ext.scatter_max(src.cuda(), index.cuda(), segments)
    assert_same(cuda, cpu)
    grad = exact_values(segments, c, dtype).cuda()
    assert torch.equal(
        torch.ops.pillar_ext.scatter_max_backward(grad, cuda[1], index.cuda()).cpu(),
        torch.ops.pillar_ext.scatter_max_backward(grad.cpu(), cpu[1], index),
    )


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32], ids=str)
@pytest.mark.parametrize("channels", [128, 6, 37])
@pytest.mark.parametrize("offset", [0, 1], ids=["aligned", "unaligned"])
def test_cuda_sorted_path_matches_cpu_on_a_canvas(dtype, channels, offset):
    # The canvas scatter's shape: most segments empty, a few crowded ones spanning hundreds
    # of the kernel's 16-row chunks (their maxima merge through the spill buffer), segments
    # that fit inside one chunk, heavy ties, NaN, -inf and signed zeros. channels 128 and 6
    # take the vector loads (16 and 2-12 bytes), 37 the scalar ones, and a src that starts
    # one element into its storage the scalar ones at every width.
    torch.manual_seed(channels + offset)
    n, segments = 60_000, 512 * 64
    src = exact_values(n + offset, channels, dtype, levels=3)[offset:]
    src[torch.rand(n, channels) < 1e-4] = float("nan")
    src[torch.rand(n, channels) < 1e-4] = float("-inf")
    src[torch.rand(n, channels) < 1e-3] = -0.0
    index = torch.randint(0, 600, (n,)) * 53 % segments
    index[torch.rand(n) < 0.05] = -1
    index[:9_000] = 17  # 9,000 rows in one segment
    index[9_000:9_700] = segments - 1  # the last segment, crowded
    index = index[torch.randperm(n)]
    cpu = pillar_ext.scatter_max(src, index, segments)
    cuda = pillar_ext.scatter_max(src.cuda(), index.cuda(), segments)
    assert_same(cuda, cpu)
    values = pillar_ext.scatter_max_values(src.cuda(), index.int().cuda(), segments)
    assert_same_values(values, cpu[0])
    numbers = ~cuda[0].isnan()
    assert torch.equal(values[numbers].signbit(), cuda[0][numbers].signbit())


@pytest.mark.cuda
def test_cuda_scatter_max_graph_capture():
    # The sorted path allocates its counts, slots and spill buffer inside the op: the
    # capture must take them from the graph's pool, and a replay must redo every step.
    src = exact_values(5_000, 64, torch.bfloat16).cuda()
    index = torch.randint(-1, 300, (5_000,)).cuda()
    index[:2_000] = 5
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out, argmax = pillar_ext.scatter_max(src, index, 300, check_index=False)
    src.copy_(exact_values(5_000, 64, torch.bfloat16).cuda())
    index.copy_(torch.randint(-1, 300, (5_000,)).cuda())
    graph.replay()
    assert_same((out, argmax), pillar_ext.scatter_max(src.cpu(), index.cpu(), 300))


@pytest.mark.cuda
def test_cuda_device_mismatch_is_reported():
    with pytest.raises(ValueError, match="src on cuda"):
        pillar_ext.scatter_max(torch.ones(3, 2, device="cuda"), torch.zeros(3, dtype=torch.long), 2)


# scatter_max_values: the maximum alone (inference). Its values are scatter_max's.


def assert_same_values(actual: torch.Tensor, expected: torch.Tensor) -> None:
    assert actual.dtype == expected.dtype and actual.shape == expected.shape
    torch.testing.assert_close(actual.cpu(), expected.cpu(), rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_values_only_equals_the_definition_and_scatter_max(case, dtype, device):
    src, index, segments = case.build(dtype)
    want, _ = loop_scatter_max(src, index, segments)
    assert_same_values(scatter_max_values_reference(src, index.long(), segments), want)
    values = pillar_ext.scatter_max_values(src.to(device), index.to(device), segments)
    assert values.device.type == device
    assert_same_values(values, want)
    # Bit for bit what scatter_max gives on the same device (a NaN's payload aside), signed
    # zeros included.
    with_argmax, _ = pillar_ext.scatter_max(src.to(device), index.to(device), segments)
    assert_same_values(values, with_argmax)
    assert torch.equal(values.cpu().isnan(), with_argmax.cpu().isnan())
    finite = ~with_argmax.isnan()
    assert torch.equal(values[finite].signbit(), with_argmax[finite].signbit())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64], ids=str)
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32], ids=str)
def test_values_only_opcheck(dtype, index_dtype, device):
    src = exact_values(30, 5, dtype).to(device)
    index = torch.randint(-1, 7, (30,), dtype=index_dtype, device=device)
    torch.library.opcheck(torch.ops.pillar_ext.scatter_max_values.default, (src, index, 7))


@needs_compiled
def test_values_only_records_the_winners_op_only_when_a_gradient_is_wanted():
    # Without a gradient nothing but the values is computed; with one, the winners op runs
    # and its backward, and neither makes an int64 tensor (scatter_max's argmax [S, C]) nor
    # any bool tensor but the [N, C] winners. (check_index=False: the check's index.max() is
    # an int64 tensor of its own.)
    src = exact_values(20, 3, torch.float32)
    index = torch.randint(-1, 500, (20,))
    want = loop_scatter_max(src, index, 500)[0]
    for grad_mode, requires_grad in [(False, True), (True, False)]:
        leaf = src.clone().requires_grad_(requires_grad)
        with torch.set_grad_enabled(grad_mode), DispatchLog() as log:
            values = pillar_ext.scatter_max_values(leaf, index, 500, check_index=False)
        assert_same_values(values, want)
        assert values.grad_fn is None
        assert [m[0] for m in log.made] == ["pillar_ext.scatter_max_values.default"], log.made
    leaf = src.clone().requires_grad_()
    with DispatchLog() as log:
        values = pillar_ext.scatter_max_values(leaf, index, 500, check_index=False)
        values.sum().backward()
    assert_same_values(values.detach(), want)
    ops = [m[0] for m in log.made]
    assert "pillar_ext.scatter_max_winners.default" in ops and "pillar_ext.scatter_max_values.default" not in ops
    assert "pillar_ext.scatter_max_winners_backward.default" in ops, ops
    assert [m for m in log.made if m[1] == torch.int64] == [], log.made
    assert [m[2] for m in log.made if m[1] == torch.bool] == [(20, 3)], log.made


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pillar_ext.scatter_max_values(torch.ones(4), torch.zeros(4, dtype=torch.long), 2), "src"),
        (lambda: pillar_ext.scatter_max_values(torch.ones(4, 2), torch.zeros(4), 2), "index"),
        (lambda: pillar_ext.scatter_max_values(torch.ones(4, 2), torch.zeros(3, dtype=torch.long), 2), "index"),
        (lambda: pillar_ext.scatter_max_values(torch.ones(4, 2), torch.zeros(4, dtype=torch.long), -1), "num_segments"),
        (
            lambda: pillar_ext.scatter_max_values(torch.ones(4, 2), torch.tensor([0, 1, 2, 1]), 2),
            "index must be < num_segments",
        ),
    ],
)
def test_values_only_bad_arguments_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@needs_compiled
def test_values_only_cpu_kernel_checks_its_arguments():
    with pytest.raises(RuntimeError, match="scatter_max_values: src must be 2-D"):
        torch.ops.pillar_ext.scatter_max_values(torch.ones(3), torch.tensor([0, 1, 1]), 3)
    with pytest.raises(RuntimeError, match="scatter_max_values: index must be int64 or int32"):
        torch.ops.pillar_ext.scatter_max_values(torch.ones(3, 2), torch.tensor([0.0, 1.0, 1.0]), 3)


@pytest.mark.parametrize("implementation", ["compiled", "reference"])
def test_values_only_skips_unchecked_out_of_range_rows(implementation, monkeypatch):
    if implementation == "compiled" and not pillar_ext.has_compiled_ops():
        pytest.skip("compiled library not loaded")
    if implementation == "reference":
        monkeypatch.setattr(scatter_max_module, "use_compiled", lambda *a: False)
    src = exact_values(30, 4, torch.float32)
    index = torch.randint(-1, 8, (30,))
    index[[3, 11, 12]] = torch.tensor([8, 9, 1000])
    kept = torch.where(index < 8, index, torch.full_like(index, -1))
    values = pillar_ext.scatter_max_values(src, index, 8, check_index=False)
    assert_same_values(values, loop_scatter_max(src, kept, 8)[0])


@pytest.mark.slow
@needs_compiled
def test_values_only_torch_compile_fullgraph():
    src = exact_values(64, 8, torch.float32)
    index = torch.randint(-1, 10, (64,))

    @torch.compile(fullgraph=True)
    def pool(s, i):
        return pillar_ext.scatter_max_values(s, i, 10, check_index=False) * 2

    assert_same_values(pool(src, index), loop_scatter_max(src, index, 10)[0] * 2)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_values_only_cuda_matches_cpu_at_scale(dtype):
    # Many rows per segment (one crowded segment spans thousands of the kernel's chunks), heavy
    # ties, signed zeros, infinities and some NaN.
    n, c, segments = 300_000, 37, 5_000
    src = exact_values(n, c, dtype, levels=3)
    src[torch.rand(n, c) < 1e-4] = float("nan")
    src[torch.rand(n, c) < 1e-4] = float("-inf")
    src[torch.rand(n, c) < 1e-3] = -0.0
    index = torch.randint(-1, segments, (n,))
    index[:50_000] = 7  # one crowded segment
    cpu = pillar_ext.scatter_max(src, index, segments)[0]
    cuda = pillar_ext.scatter_max_values(src.cuda(), index.cuda(), segments)
    assert_same_values(cuda, cpu)
    with_argmax = pillar_ext.scatter_max(src.cuda(), index.cuda(), segments)[0]
    assert_same_values(cuda, with_argmax)
    finite = ~with_argmax.isnan()
    assert torch.equal(cuda[finite].signbit(), with_argmax[finite].signbit())  # -0 stored as +0


@pytest.mark.cuda
def test_values_only_cuda_graph_capture():
    src = exact_values(5_000, 16, torch.bfloat16).cuda()
    index = torch.randint(-1, 300, (5_000,)).cuda()
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = pillar_ext.scatter_max_values(src, index, 300, check_index=False)
    src.copy_(exact_values(5_000, 16, torch.bfloat16).cuda())
    graph.replay()
    assert_same_values(captured, pillar_ext.scatter_max(src.cpu(), index.cpu(), 300)[0])


# scatter_max_winners: the differentiable scatter_max_values. winners[i, c] marks the row that
# scatter_max's argmax names; the backward sends grad_out there and nowhere else.


def winners_from_argmax(argmax: torch.Tensor, rows: int) -> torch.Tensor:
    """The ``[rows, C]`` bool mask of the rows an ``argmax [S, C]`` names (on its device)."""
    mask = torch.zeros(rows, argmax.shape[1], dtype=torch.bool, device=argmax.device)
    seg, col = (argmax >= 0).nonzero(as_tuple=True)
    mask[argmax[seg, col], col] = True
    return mask


def _unchecked_out_of_range_case(dtype):
    src = exact_values(40, 4, dtype)
    index = torch.randint(-1, 6, (40,))
    index[[2, 9, 30]] = torch.tensor([6, 7, 10_000])
    return src, index, 6


WINNER_CASES = [
    *CASES,
    Case("C = 0", lambda d: (torch.empty(7, 0, dtype=d), torch.randint(-1, 3, (7,)), 3)),
    Case("one row", lambda d: (exact_values(1, 5, d), torch.tensor([2]), 4)),
    Case("out-of-range index, unchecked", _unchecked_out_of_range_case),
]


def skipped_as_negative(index: torch.Tensor, segments: int) -> torch.Tensor:
    """index with every entry >= segments made -1 (what the kernels do with them)."""
    return torch.where(index < segments, index, torch.full_like(index, -1))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("case", WINNER_CASES, ids=lambda c: c.name)
def test_winners_are_the_rows_scatter_max_names(case, dtype, device):
    src, index, segments = case.build(dtype)
    want_out, want_argmax = loop_scatter_max(src, skipped_as_negative(index, segments), segments)
    want = winners_from_argmax(want_argmax, src.shape[0])
    ref_out, ref_winners = scatter_max_winners_reference(src, index.long(), segments)
    assert ref_winners.dtype == torch.bool and torch.equal(ref_winners, want)
    assert_same_values(ref_out, want_out)
    if not _loader.LOADED:
        return
    src, index = src.to(device), index.to(device)
    out, winners = torch.ops.pillar_ext.scatter_max_winners(src, index, segments)
    assert winners.dtype == torch.bool and winners.shape == src.shape and winners.device.type == device
    assert torch.equal(winners.cpu(), want)
    assert_same_values(out, want_out)
    # What scatter_max gives on this device: its argmax's rows, its values bit for bit.
    with_argmax, argmax = torch.ops.pillar_ext.scatter_max(src, index, segments)
    assert torch.equal(winners, winners_from_argmax(argmax, src.shape[0]))
    assert_same_values(out, with_argmax)
    finite = ~with_argmax.isnan()
    assert torch.equal(out[finite].signbit(), with_argmax[finite].signbit())


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("case", WINNER_CASES, ids=lambda c: c.name)
def test_winners_backward_is_scatter_max_backward(case, dtype, device):
    src, index, segments = case.build(dtype)
    src, index = src.to(device), index.to(device)
    grad_out = exact_values(segments, src.shape[1], dtype).to(device)
    _, winners = torch.ops.pillar_ext.scatter_max_winners(src, index, segments)
    _, argmax = torch.ops.pillar_ext.scatter_max(src, index, segments)
    grad = torch.ops.pillar_ext.scatter_max_winners_backward(grad_out, winners, index)
    assert grad.dtype == dtype and grad.shape == src.shape
    assert torch.equal(grad, torch.ops.pillar_ext.scatter_max_backward(grad_out, argmax, index))
    assert torch.equal(grad, scatter_max_winners_backward_reference(grad_out, winners, index))
    skipped = (index < 0) | (index >= segments)
    assert torch.all(grad[skipped] == 0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("case", WINNER_CASES, ids=lambda c: c.name)
@pytest.mark.parametrize("implementation", ["compiled", "reference"])
def test_values_only_gradient_is_scatter_max_gradient(implementation, case, dtype, device, monkeypatch):
    if implementation == "compiled" and not _loader.LOADED:
        pytest.skip("compiled library not loaded")
    if implementation == "reference":
        monkeypatch.setattr(scatter_max_module, "use_compiled", lambda *a: False)
    src, index, segments = case.build(dtype)
    src, index = src.to(device), index.to(device)
    grad = exact_values(segments, src.shape[1], dtype).to(device)
    leaf = src.clone().requires_grad_()
    values = pillar_ext.scatter_max_values(leaf, index, segments, check_index=False)
    assert values.requires_grad
    values.backward(grad)
    argmax_leaf = src.clone().requires_grad_()
    with_argmax, _ = pillar_ext.scatter_max(argmax_leaf, index, segments, check_index=False)
    with_argmax.backward(grad)
    assert_same_values(values.detach(), with_argmax.detach())
    assert torch.equal(leaf.grad, argmax_leaf.grad)
    # And the definition's: each output gradient on its segment's lowest winning row.
    _, want_argmax = loop_scatter_max(src, skipped_as_negative(index, segments).cpu(), segments)
    want = torch.zeros(src.shape, dtype=torch.float64)
    seg, col = (want_argmax >= 0).nonzero(as_tuple=True)
    want[want_argmax[seg, col], col] = grad.cpu().double()[seg, col]
    assert torch.equal(leaf.grad.cpu().double(), want)


def test_values_only_gradient_goes_to_the_lowest_tied_row():
    src = torch.tensor([[2.0, 1.0], [2.0, float("nan")], [2.0, float("nan")], [-0.0, 0.0], [0.0, -0.0]])
    index = torch.tensor([0, 0, 0, 1, 1])
    leaf = src.clone().requires_grad_()
    pillar_ext.scatter_max_values(leaf, index, 2).backward(torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
    assert leaf.grad.tolist() == [[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [3.0, 4.0], [0.0, 0.0]]


@pytest.mark.parametrize("device", DEVICES)
def test_values_only_gradcheck_float64(device):
    # Distinct values: no ties, so the maximum is differentiable at the test point.
    n, c, segments = 14, 3, 5
    src = torch.randperm(n * c, dtype=torch.float64).view(n, c).to(device).requires_grad_()
    index = torch.randint(-1, segments, (n,), device=device)
    assert torch.autograd.gradcheck(lambda s: pillar_ext.scatter_max_values(s, index, segments), (src,))


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32], ids=str)
def test_winners_opcheck(dtype, index_dtype, device):
    src = exact_values(30, 5, dtype).to(device).requires_grad_()
    index = torch.randint(-1, 7, (30,), dtype=index_dtype, device=device)
    torch.library.opcheck(torch.ops.pillar_ext.scatter_max_winners.default, (src, index, 7))
    _, winners = torch.ops.pillar_ext.scatter_max_winners(src.detach(), index, 7)
    grad_out = exact_values(7, 5, dtype).to(device)
    torch.library.opcheck(torch.ops.pillar_ext.scatter_max_winners_backward.default, (grad_out, winners, index))


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32, torch.float64], ids=str)
def test_winners_backward_reads_views_at_any_offset(dtype, device):
    # grad_out and winners one element into their storage: the CUDA kernel must fall back
    # from its vector loads (16 bytes of grad_out, 8 of winners) rather than misread.
    n, c, segments = 300, 16, 40
    src = exact_values(n, c, dtype).to(device)
    index = torch.randint(-1, segments, (n,), device=device)
    _, winners = torch.ops.pillar_ext.scatter_max_winners(src, index, segments)
    grad_out = exact_values(segments, c, dtype).to(device)
    want = torch.ops.pillar_ext.scatter_max_winners_backward(grad_out, winners, index)
    for shift_grad, shift_winners in [(1, 0), (0, 1), (0, 4), (3, 5)]:
        g = torch.zeros(segments * c + shift_grad, dtype=dtype, device=device)
        g[shift_grad:] = grad_out.flatten()
        w = torch.zeros(n * c + shift_winners, dtype=torch.bool, device=device)
        w[shift_winners:] = winners.flatten()
        got = torch.ops.pillar_ext.scatter_max_winners_backward(
            g[shift_grad:].view(segments, c), w[shift_winners:].view(n, c), index
        )
        assert torch.equal(got, want), (shift_grad, shift_winners)
    assert torch.equal(want, scatter_max_winners_backward_reference(grad_out, winners, index))


@needs_compiled
def test_winners_kernels_check_their_arguments():
    op = torch.ops.pillar_ext
    with pytest.raises(RuntimeError, match="scatter_max_winners: src must be 2-D"):
        op.scatter_max_winners(torch.ones(3), torch.tensor([0, 1, 1]), 3)
    with pytest.raises(RuntimeError, match="scatter_max_winners: index must be int64 or int32"):
        op.scatter_max_winners(torch.ones(3, 2), torch.tensor([0.0, 1.0, 1.0]), 3)
    index = torch.tensor([0, 1, 1])
    with pytest.raises(RuntimeError, match="winners must be bool"):
        op.scatter_max_winners_backward(torch.ones(2, 2), torch.zeros(3, 2, dtype=torch.uint8), index)
    with pytest.raises(RuntimeError, match=r"winners must be \[N, C\] = \[3, 2\]"):
        op.scatter_max_winners_backward(torch.ones(2, 2), torch.zeros(2, 2, dtype=torch.bool), index)
    with pytest.raises(RuntimeError, match="grad_out must be 2-D"):
        op.scatter_max_winners_backward(torch.ones(2), torch.zeros(3, 2, dtype=torch.bool), index)


@pytest.mark.slow
@needs_compiled
def test_values_only_torch_compile_fullgraph_with_gradient():
    src = exact_values(64, 8, torch.float32).requires_grad_()
    index = torch.randint(-1, 10, (64,))

    @torch.compile(fullgraph=True)
    def pool(s, i):
        return pillar_ext.scatter_max_values(s, i, 10, check_index=False) * 2

    out = pool(src, index)
    assert_same_values(out.detach(), loop_scatter_max(src.detach(), index, 10)[0] * 2)
    out.sum().backward()
    ref = src.detach().clone().requires_grad_()
    (pillar_ext.scatter_max(ref, index, 10)[0] * 2).sum().backward()
    assert torch.equal(src.grad, ref.grad)


def pillar_canvas_index(rows: int, segments: int, occupied: int, seed: int) -> torch.Tensor:
    """LiDAR-like pillar indices: ``occupied`` random cells of ``segments``, a skewed number of
    rows each (dense near the sensor), in scan order; 2% of the rows skipped (-1)."""
    gen = torch.Generator().manual_seed(seed)
    cells = torch.randperm(segments, generator=gen)[:occupied]
    weight = torch.rand(occupied, generator=gen) ** 4 + 1e-3
    index = cells[torch.multinomial(weight, rows, replacement=True, generator=gen)]
    index[torch.rand(rows, generator=gen) < 0.02] = -1
    return index


@pytest.mark.cuda
def test_winners_cuda_matches_cpu_on_the_batch_8_canvas():
    # The training step's scatter: 8 x 512 x 512 pillars, 1.2M points in ~5% of them, 128
    # bf16 channels; against the CPU kernel and CUDA's own scatter_max, forward and backward.
    torch.manual_seed(0)
    n, c, segments = 1_200_000, 128, 8 * 512 * 512
    index = pillar_canvas_index(n, segments, segments // 20, seed=0)
    src = exact_values(n, c, torch.bfloat16, levels=6)
    src[torch.rand(n, c) < 1e-5] = float("nan")
    cpu_out, cpu_winners = torch.ops.pillar_ext.scatter_max_winners(src, index, segments)
    src_d, index_d = src.cuda(), index.cuda()
    out, winners = torch.ops.pillar_ext.scatter_max_winners(src_d, index_d, segments)
    assert torch.equal(winners.cpu(), cpu_winners)
    assert_same_values(out, cpu_out)
    with_argmax, argmax = torch.ops.pillar_ext.scatter_max(src_d, index_d, segments)
    assert torch.equal(winners, winners_from_argmax(argmax, n))
    assert_same_values(out, with_argmax)
    del with_argmax
    grad_out = exact_values(segments, c, torch.bfloat16)
    grad = torch.ops.pillar_ext.scatter_max_winners_backward(grad_out.cuda(), winners, index_d)
    assert torch.equal(grad, torch.ops.pillar_ext.scatter_max_backward(grad_out.cuda(), argmax, index_d))
    assert torch.equal(grad.cpu(), torch.ops.pillar_ext.scatter_max_winners_backward(grad_out, cpu_winners, index))


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("channels", [128, 37])
@pytest.mark.parametrize("offset", [0, 1], ids=["aligned", "unaligned"])
def test_winners_cuda_matches_cpu_with_pillars_spanning_chunks(dtype, channels, offset):
    # Pillars of 1,000 to 4,000 rows span hundreds of the kernel's 16-row chunks, so their
    # winners come out of the spill buffer; singles and small pillars stay inside one chunk.
    # Heavy ties (a lattice of 5 values), NaN, -inf and signed zeros; int32 indices.
    torch.manual_seed(channels + offset)
    segments = 20_000
    crowded = [torch.full((int(k),), s) for s, k in zip(range(3, 20_000, 997), torch.randint(1_000, 4_000, (21,)))]
    index = torch.cat([*crowded, torch.randint(-1, segments, (30_000,))])
    n = index.shape[0]
    index = index[torch.randperm(n)].int()
    src = exact_values(n + offset, channels, dtype, levels=2)[offset:]
    src[torch.rand(n, channels) < 1e-4] = float("nan")
    src[torch.rand(n, channels) < 1e-4] = float("-inf")
    src[torch.rand(n, channels) < 1e-2] = -0.0
    cpu_out, cpu_winners = torch.ops.pillar_ext.scatter_max_winners(src, index, segments)
    out, winners = torch.ops.pillar_ext.scatter_max_winners(src.cuda(), index.cuda(), segments)
    assert torch.equal(winners.cpu(), cpu_winners)
    assert_same_values(out, cpu_out)
    _, argmax = torch.ops.pillar_ext.scatter_max(src.cuda(), index.cuda(), segments)
    assert torch.equal(winners, winners_from_argmax(argmax, n))
    assert int(winners.sum()) == int((argmax >= 0).sum())  # one winner per filled cell
    grad_out = exact_values(segments, channels, dtype)
    assert torch.equal(
        torch.ops.pillar_ext.scatter_max_winners_backward(grad_out.cuda(), winners, index.cuda()).cpu(),
        torch.ops.pillar_ext.scatter_max_winners_backward(grad_out, cpu_winners, index),
    )


@pytest.mark.cuda
def test_winners_cuda_graph_capture():
    # Forward and backward captured: the replay must redo the winners' zero fill and every
    # step of the sorted path on the new inputs.
    src = exact_values(5_000, 64, torch.bfloat16).cuda()
    index = torch.randint(-1, 300, (5_000,)).cuda()
    index[:2_000] = 5
    grad_out = exact_values(300, 64, torch.bfloat16).cuda()
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out, winners = torch.ops.pillar_ext.scatter_max_winners(src, index, 300)
        grad = torch.ops.pillar_ext.scatter_max_winners_backward(grad_out, winners, index)
    src.copy_(exact_values(5_000, 64, torch.bfloat16).cuda())
    index.copy_(torch.randint(-1, 300, (5_000,)).cuda())
    grad_out.copy_(exact_values(300, 64, torch.bfloat16).cuda())
    graph.replay()
    want_out, want_winners = torch.ops.pillar_ext.scatter_max_winners(src.cpu(), index.cpu(), 300)
    assert torch.equal(winners.cpu(), want_winners)
    assert_same_values(out, want_out)
    want_grad = torch.ops.pillar_ext.scatter_max_winners_backward(grad_out.cpu(), want_winners, index.cpu())
    assert torch.equal(grad.cpu(), want_grad)
