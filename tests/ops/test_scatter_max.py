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

import pillar_ext
from pillar_ext import _loader
from pillar_ext.reference import scatter_max_reference, scatter_max_values_reference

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


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
def test_backward_makes_no_gradient_for_argmax(device):
    # argmax takes no gradient; a zero tensor materialised for it would be an int64 fill of
    # segments x channels (a whole canvas) in every training step.
    from torch.utils._python_dispatch import TorchDispatchMode

    class Shapes(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.made = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in out if isinstance(out, (tuple, list)) else [out]:
                if isinstance(t, torch.Tensor):
                    self.made.append((str(func), t.dtype, tuple(t.shape)))
            return out

    leaf = exact_values(30, 4, torch.float32).to(device).requires_grad_()
    out, _ = pillar_ext.scatter_max(leaf, torch.randint(-1, 500, (30,), device=device), 500)
    loss = out.sum()
    with Shapes() as log:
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


def test_values_only_refuses_a_gradient_and_runs_without_one():
    src = exact_values(20, 3, torch.float32).requires_grad_()
    index = torch.randint(-1, 5, (20,))
    with pytest.raises(ValueError, match="scatter_max_values has no gradient"):
        pillar_ext.scatter_max_values(src, index, 5)
    with torch.no_grad():
        values = pillar_ext.scatter_max_values(src, index, 5)
    assert_same_values(values, loop_scatter_max(src.detach(), index, 5)[0])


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
