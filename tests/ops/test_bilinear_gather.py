"""bilinear_gather: the compiled kernels against grid_sample (the oracle) and the reference,
edge cases, gradients, registration (opcheck), torch.compile, autocast and argument errors."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

import pillar_ext
from pillar_ext import _loader
from pillar_ext.reference import bilinear_gather_reference

DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]
MODES = ["bilinear", "nearest"]
LAYOUTS = ["contiguous", "channels_last", "strided"]
needs_compiled = pytest.mark.skipif(not _loader.LOADED, reason="pillar_ext._C is not built")

# Against a float64 oracle: the kernels round once from float32 (float64 for float64).
TOLERANCE = {
    torch.float16: dict(rtol=2e-3, atol=2e-3),
    torch.bfloat16: dict(rtol=1.6e-2, atol=1.6e-2),
    torch.float32: dict(rtol=1e-5, atol=1e-5),
    torch.float64: dict(rtol=1e-12, atol=1e-12),
}


def grid_sample_oracle(grid, coords, batch_index, mode):
    """The stated definition: grid_sample(align_corners=False, zeros) in float64 after
    normalising the cell coordinates by W and H, one frame at a time."""
    b, c, h, w = grid.shape
    out = torch.zeros(coords.shape[0], c, dtype=torch.float64, device=grid.device)
    for frame in range(b):
        rows = (batch_index == frame).nonzero().flatten()
        if rows.numel() == 0:
            continue
        xy = coords[rows].double()
        norm = torch.stack([xy[:, 0] / w * 2 - 1, xy[:, 1] / h * 2 - 1], dim=1).view(1, 1, -1, 2)
        picked = F.grid_sample(
            grid[frame : frame + 1].double(), norm, mode=mode, padding_mode="zeros", align_corners=False
        )
        out[rows] = picked.view(c, -1).t()
    return out


def make_grid(b, c, h, w, dtype, layout, device="cpu"):
    """A grid in the given memory layout; "strided" is neither contiguous nor channels-last."""
    values = (torch.randn(b, c, h, w, dtype=torch.float64) * 2).to(dtype)
    if layout == "channels_last":
        values = values.contiguous(memory_format=torch.channels_last)
    elif layout == "strided":
        values = values.transpose(2, 3).contiguous().transpose(2, 3)  # W-major planes
    return values.to(device)


def spread_coords(n, h, w, margin=1.5):
    """Positions over the grid and a margin around it (outside points included)."""
    low = torch.tensor([-margin, -margin])
    span = torch.tensor([w + 2 * margin, h + 2 * margin])
    return torch.rand(n, 2, dtype=torch.float64) * span + low


SHAPES = [(2, 5, 6, 7), (1, 3, 1, 1), (1, 4, 1, 9), (2, 4, 8, 1), (3, 33, 5, 4)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_matches_grid_sample(shape, dtype, layout, mode, device):
    b, c, h, w = shape
    grid = make_grid(b, c, h, w, dtype, layout)
    coords = spread_coords(60, h, w).float()
    batch_index = torch.randint(0, b, (60,))
    expected = grid_sample_oracle(grid, coords, batch_index, mode)
    got = pillar_ext.bilinear_gather(grid.to(device), coords.to(device), batch_index.to(device), mode)
    assert got.dtype == dtype and got.shape == (60, c) and got.device.type == device
    torch.testing.assert_close(got.cpu().double(), expected, **TOLERANCE[dtype])
    ref = bilinear_gather_reference(grid, coords, batch_index, mode)
    torch.testing.assert_close(ref.double(), expected, **TOLERANCE[dtype])
    if device == "cuda" and _loader.LOADED:
        cpu = torch.ops.pillar_ext.bilinear_gather(grid, coords, batch_index, mode)
        torch.testing.assert_close(got.cpu(), cpu, **TOLERANCE[dtype])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_cell_centres_return_the_cell(dtype, mode, device):
    b, c, h, w = 2, 6, 4, 5
    grid = make_grid(b, c, h, w, dtype, "channels_last", device)
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    centres = torch.stack([cols.flatten() + 0.5, rows.flatten() + 0.5], dim=1)
    coords = centres.repeat(b, 1).to(device)
    batch_index = torch.arange(b).repeat_interleave(h * w).to(device)
    got = pillar_ext.bilinear_gather(grid, coords, batch_index, mode)
    want = grid.permute(0, 2, 3, 1).reshape(b * h * w, c)
    if _loader.LOADED:
        assert torch.equal(got, want)  # the kernels compute x - 0.5 exactly
    else:  # the grid_sample fallback normalises by W and H and may miss by an ulp
        torch.testing.assert_close(got, want, **TOLERANCE[dtype])


@pytest.mark.parametrize("device", DEVICES)
def test_borders_and_outside(device):
    grid = torch.arange(1.0, 13.0).view(1, 1, 3, 4).to(device)
    coords = torch.tensor(
        [
            [0.0, 0.5],  # left edge of cell (0, 0): half of it, the other half is outside
            [4.0, 2.5],  # right edge of cell (2, 3)
            [0.5, 3.0],  # bottom edge of cell (2, 0)
            [-0.5, 0.5],  # a cell width outside: nothing
            [-0.25, -0.25],  # the outside corner: a sixteenth of cell (0, 0)
            [1e30, 1.0],  # far outside, no integer overflow
            [2.0, -1e30],
        ],
        device=device,
    )
    got = pillar_ext.bilinear_gather(grid, coords)
    want = torch.tensor([[0.5], [6.0], [4.5], [0.0], [1 / 16], [0.0], [0.0]], device=device)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(
        got.double(), grid_sample_oracle(grid, coords, torch.zeros(7, dtype=torch.long, device=device), "bilinear")
    )


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", MODES)
def test_non_finite_coordinates_give_nan(mode, device):
    grid = torch.randn(1, 3, 4, 4, device=device)
    coords = torch.tensor([[float("nan"), 1.0], [1.0, float("inf")], [1.5, 1.5]], device=device)
    got = pillar_ext.bilinear_gather(grid, coords, mode=mode)
    assert torch.isnan(got[:2]).all() and torch.isfinite(got[2]).all()
    ref = bilinear_gather_reference(grid, coords, torch.zeros(3, dtype=torch.long, device=device), mode)
    torch.testing.assert_close(got, ref, equal_nan=True)


@pytest.mark.parametrize("device", DEVICES)
def test_nearest_rounds_half_way_to_even(device):
    # W = H = 8: the normalised positions are exact, so grid_sample sees the same ties.
    grid = torch.arange(64.0).view(1, 1, 8, 8).to(device)
    xs = torch.arange(0.0, 9.0)  # x = k is half-way between the centres k - 0.5 and k + 0.5
    coords = torch.stack([xs, torch.full_like(xs, 3.5)], dim=1).to(device)
    got = pillar_ext.bilinear_gather(grid, coords, mode="nearest").flatten().cpu()
    expected = []
    for x in xs.tolist():
        col = round(x - 0.5)  # Python rounds half to even
        expected.append(3 * 8 + col if 0 <= col < 8 else 0.0)
    assert got.tolist() == expected
    oracle = grid_sample_oracle(grid, coords, torch.zeros(9, dtype=torch.long, device=device), "nearest")
    assert got.tolist() == oracle.flatten().tolist()


@pytest.mark.parametrize("device", DEVICES)
def test_batch_index_selects_the_frame_and_defaults_to_zero(device):
    grid = make_grid(3, 4, 5, 5, torch.float32, "channels_last", device)
    coords = spread_coords(30, 5, 5, margin=0).float().to(device)
    frames = torch.randint(0, 3, (30,), device=device)
    got = pillar_ext.bilinear_gather(grid, coords, frames)
    for frame in range(3):
        one = pillar_ext.bilinear_gather(grid[frame : frame + 1], coords)
        assert torch.equal(got[frames == frame], one[frames == frame])
    int32 = pillar_ext.bilinear_gather(grid, coords, frames.int())
    assert torch.equal(got, int32)


@pytest.mark.parametrize("device", DEVICES)
def test_check_index_false_reads_nothing_back_and_gives_the_same_features(device, monkeypatch):
    grid = make_grid(3, 4, 5, 5, torch.float32, "channels_last", device)
    coords = spread_coords(30, 5, 5, margin=0).float().to(device)
    frames = torch.randint(0, 3, (30,), device=device)
    checked = pillar_ext.bilinear_gather(grid, coords, frames)
    with pytest.raises(ValueError, match=r"batch_index must lie in \[0, 3\)"):
        pillar_ext.bilinear_gather(grid, coords, torch.full_like(frames, 3))

    def no_read_back(*args, **kwargs):
        raise AssertionError("check_index=False must not read batch_index back")

    monkeypatch.setattr(torch, "aminmax", no_read_back)
    assert torch.equal(pillar_ext.bilinear_gather(grid, coords, frames, check_index=False), checked)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_gradient_matches_grid_sample(dtype, layout, mode, device):
    b, c, h, w = 2, 5, 6, 7
    grid = make_grid(b, c, h, w, dtype, layout, device).requires_grad_()
    coords = spread_coords(80, h, w).float().to(device)
    frames = torch.randint(0, b, (80,), device=device)
    upstream = torch.randn(80, c, dtype=torch.float64, device=device)
    out = pillar_ext.bilinear_gather(grid, coords, frames, mode)
    # autograd.grad hands back the backward's own tensor (.grad would be re-laid out).
    (grad,) = torch.autograd.grad(out, grid, upstream.to(dtype))
    oracle_grid = grid.detach().double().requires_grad_()
    grid_sample_oracle(oracle_grid, coords, frames, mode).backward(upstream)
    assert grad.dtype == dtype and grad.shape == grid.shape
    if _loader.LOADED:  # (the grid_sample fallback lays out its gradient as it likes)
        if layout == "channels_last":
            assert grad.is_contiguous(memory_format=torch.channels_last)
        else:
            assert grad.is_contiguous()
    tol = dict(TOLERANCE[dtype])
    if dtype in (torch.float16, torch.bfloat16):  # upstream itself was rounded
        tol = {k: v * 4 for k, v in tol.items()}
    torch.testing.assert_close(grad.double(), oracle_grid.grad, **tol)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", MODES)
def test_gradcheck_float64(mode, device):
    grid = torch.randn(2, 3, 4, 5, dtype=torch.float64, device=device).requires_grad_()
    coords = spread_coords(12, 4, 5, margin=0.7).to(device)
    frames = torch.randint(0, 2, (12,), device=device)
    assert torch.autograd.gradcheck(lambda g: pillar_ext.bilinear_gather(g, coords, frames, mode), (grid,))


@needs_compiled
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64], ids=str)
def test_opcheck(dtype, layout, mode, device):
    grid = make_grid(2, 4, 5, 6, dtype, layout, device).requires_grad_()
    coords = spread_coords(20, 5, 6).to(torch.float32 if dtype != torch.float64 else dtype).to(device)
    frames = torch.randint(0, 2, (20,), device=device)
    torch.library.opcheck(torch.ops.pillar_ext.bilinear_gather.default, (grid, coords, frames, mode))
    grad_out = torch.randn(20, 4, device=device).to(dtype)
    torch.library.opcheck(
        torch.ops.pillar_ext.bilinear_gather_backward.default,
        (grad_out, coords, frames, [2, 4, 5, 6], mode, layout == "channels_last"),
    )


@pytest.mark.slow
@needs_compiled
def test_torch_compile_fullgraph_compiled_kernels():
    grid = make_grid(2, 8, 6, 6, torch.float32, "channels_last").requires_grad_()
    coords = spread_coords(40, 6, 6).float()
    frames = torch.randint(0, 2, (40,))

    @torch.compile(fullgraph=True)
    def sample(g, xy, f):
        return pillar_ext.bilinear_gather(g, xy, f) * 3

    got = sample(grid, coords, frames)
    torch.testing.assert_close(
        got.double(), 3 * grid_sample_oracle(grid.detach(), coords, frames, "bilinear"), **TOLERANCE[torch.float32]
    )
    got.sum().backward()
    ref = grid.detach().clone().requires_grad_()
    (pillar_ext.bilinear_gather(ref, coords, frames) * 3).sum().backward()
    torch.testing.assert_close(grid.grad, ref.grad)


@pytest.mark.slow
def test_torch_compile_fullgraph_reference():
    grid = make_grid(2, 8, 6, 6, torch.float32, "channels_last")
    coords = spread_coords(40, 6, 6).float()
    frames = torch.randint(0, 2, (40,))
    compiled = torch.compile(bilinear_gather_reference, fullgraph=True)
    for mode in MODES:
        torch.testing.assert_close(
            compiled(grid, coords, frames, mode).double(),
            grid_sample_oracle(grid, coords, frames, mode),
            **TOLERANCE[torch.float32],
        )


@pytest.mark.slow
def test_torch_compile_fullgraph_fallback_path():
    code = (
        "import torch, pillar_ext\n"
        "assert not pillar_ext.has_compiled_ops()\n"
        "grid = torch.randn(2, 4, 5, 5, requires_grad=True); xy = torch.rand(30, 2) * 5\n"
        "f = torch.compile(lambda g, c, b: pillar_ext.bilinear_gather(g, c, b), fullgraph=True)\n"
        "b = torch.randint(0, 2, (30,))\n"
        "out = f(grid, xy, b)\n"
        "want = pillar_ext.reference.bilinear_gather_reference(grid, xy, b)\n"
        "torch.testing.assert_close(out, want); out.sum().backward(); assert grid.grad is not None\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PILLAR_EXT_FORCE_REFERENCE": "1"}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-3000:]


def test_autocast_keeps_half_precision_features():
    conv = torch.nn.Conv2d(3, 8, 3, padding=1)
    image = torch.randn(1, 3, 6, 6)
    coords = spread_coords(20, 6, 6, margin=0).float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        grid = conv(image)
        got = pillar_ext.bilinear_gather(grid, coords)
    assert grid.dtype == got.dtype == torch.bfloat16
    torch.testing.assert_close(
        got.double(),
        grid_sample_oracle(grid.detach(), coords, torch.zeros(20, dtype=torch.long), "bilinear"),
        **TOLERANCE[torch.bfloat16],
    )
    got.float().sum().backward()
    assert conv.weight.grad is not None and torch.isfinite(conv.weight.grad).all()


def test_coords_receive_no_gradient():
    grid = torch.randn(1, 2, 3, 3, requires_grad=True)
    coords = (torch.rand(5, 2) * 3).requires_grad_()
    pillar_ext.bilinear_gather(grid, coords).sum().backward()
    assert grid.grad is not None
    assert coords.grad is None or not coords.grad.any()


GRID = torch.zeros(2, 3, 4, 4)
XY = torch.ones(5, 2)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pillar_ext.bilinear_gather(torch.zeros(3, 4, 4), XY), "grid"),
        (lambda: pillar_ext.bilinear_gather(GRID.long(), XY), "grid"),
        (lambda: pillar_ext.bilinear_gather(GRID, torch.ones(5, 3)), "coords"),
        (lambda: pillar_ext.bilinear_gather(GRID, torch.ones(5, 2, dtype=torch.long)), "coords"),
        (lambda: pillar_ext.bilinear_gather(GRID, XY, mode="bicubic"), "mode"),
        (lambda: pillar_ext.bilinear_gather(GRID, XY, torch.zeros(5)), "batch_index"),
        (lambda: pillar_ext.bilinear_gather(GRID, XY, torch.zeros(4, dtype=torch.long)), "batch_index"),
        (lambda: pillar_ext.bilinear_gather(GRID, XY, torch.tensor([0, 1, 2, 0, 0])), "batch_index"),
        (lambda: pillar_ext.bilinear_gather(GRID, XY, torch.tensor([0, -1, 0, 0, 0])), "batch_index"),
        (lambda: pillar_ext.bilinear_gather(torch.zeros(0, 3, 4, 4), XY), "grid"),
        (
            lambda: pillar_ext.bilinear_gather(GRID, XY, torch.tensor([0, 1, 0, 0, 0], dtype=torch.int32) + 1),
            "batch_index",
        ),
    ],
)
def test_bad_arguments_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@needs_compiled
def test_cpu_kernel_checks_its_arguments():
    op = torch.ops.pillar_ext
    frames = torch.zeros(5, dtype=torch.long)
    with pytest.raises(RuntimeError, match="batch_index must lie in"):
        op.bilinear_gather(GRID, XY, torch.tensor([0, 0, 2, 0, 0]), "bilinear")
    with pytest.raises(RuntimeError, match="mode must be"):
        op.bilinear_gather(GRID, XY, frames, "area")
    with pytest.raises(RuntimeError, match="coords must be float32 or float64"):
        op.bilinear_gather(GRID, XY.half(), frames, "bilinear")
    with pytest.raises(RuntimeError, match="grad_out must be"):
        op.bilinear_gather_backward(torch.ones(5, 2), XY, frames, [2, 3, 4, 4], "bilinear", False)
    with pytest.raises(RuntimeError, match="grid_size"):
        op.bilinear_gather_backward(torch.ones(5, 3), XY, frames, [2, 3, 4], "bilinear", False)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("mode", MODES)
def test_cuda_matches_cpu_at_scale(dtype, mode):
    b, c, h, w = 2, 64, 128, 96
    grid = make_grid(b, c, h, w, dtype, "channels_last")
    coords = spread_coords(50_000, h, w).float()
    frames = torch.randint(0, b, (50_000,))
    cpu = pillar_ext.bilinear_gather(grid, coords, frames, mode)
    cuda = pillar_ext.bilinear_gather(grid.cuda(), coords.cuda(), frames.cuda(), mode)
    torch.testing.assert_close(cuda.cpu(), cpu, **TOLERANCE[dtype])
    upstream = torch.randn(50_000, c).to(dtype)
    args = (coords, frames, [b, c, h, w], mode, True)
    grad_cpu = torch.ops.pillar_ext.bilinear_gather_backward(upstream, *args)
    grad_cuda = torch.ops.pillar_ext.bilinear_gather_backward(upstream.cuda(), coords.cuda(), frames.cuda(), *args[2:])
    assert grad_cuda.is_contiguous(memory_format=torch.channels_last)
    # Sums in another order (atomics): compare at the precision of the sum.
    scale = grad_cpu.double().abs().max().item()
    torch.testing.assert_close(
        grad_cuda.cpu().double(),
        grad_cpu.double(),
        rtol=TOLERANCE[dtype]["rtol"] * 4,
        atol=TOLERANCE[dtype]["atol"] * 4 * scale,
    )


@pytest.mark.cuda
def test_cuda_kernel_treats_a_missing_frame_as_outside():
    grid = torch.randn(1, 4, 3, 3, device="cuda")
    coords = torch.full((2, 2), 1.5, device="cuda")
    got = torch.ops.pillar_ext.bilinear_gather(grid, coords, torch.tensor([0, 7], device="cuda"), "bilinear")
    assert torch.equal(got[1], torch.zeros(4, device="cuda"))
    torch.testing.assert_close(got[0], grid[0, :, 1, 1])


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("channels", [384, 128, 36])
def test_cuda_vector_kernels_equal_the_strided_ones(dtype, mode, channels):
    # A channels-last grid whose channels fill 16-byte vectors takes the vector forward (and
    # the owner-computes backward); the same values laid out contiguously, or one channel
    # into their storage (misaligned), take the one-channel kernels. 36 channels fill no
    # bf16 / fp16 vector: those fall back too (to the float4 atomics on sm_90). The forward
    # computes each channel in the same order either way, so it must agree bit for bit; the
    # backward's sums are in another order, so to the precision of the sum.
    b, h, w, n = 2, 40, 56, 30_000
    values = make_grid(b, channels + 1, h, w, dtype, "contiguous", "cuda")
    last = values[:, 1:].contiguous(memory_format=torch.channels_last)
    plain = last.contiguous()
    shifted = values.contiguous(memory_format=torch.channels_last)[:, 1:]  # misaligned by one
    assert torch.equal(shifted, last) and shifted.data_ptr() % 16 != 0
    coords = spread_coords(n, h, w).float().cuda()
    frames = torch.randint(0, b, (n,), device="cuda")
    want = pillar_ext.bilinear_gather(plain, coords, frames, mode)
    for grid in (last, shifted):
        got = pillar_ext.bilinear_gather(grid, coords, frames, mode)
        assert torch.equal(got.view(torch.uint8), want.view(torch.uint8))
    cpu = pillar_ext.bilinear_gather(last.cpu(), coords.cpu(), frames.cpu(), mode)
    torch.testing.assert_close(want.cpu(), cpu, **TOLERANCE[dtype])

    upstream = torch.randn(n, channels, device="cuda").to(dtype)
    grad = {
        fmt: torch.ops.pillar_ext.bilinear_gather_backward(upstream, coords, frames, [b, channels, h, w], mode, fmt)
        for fmt in (True, False)
    }
    assert grad[True].is_contiguous(memory_format=torch.channels_last) and grad[False].is_contiguous()
    scale = grad[False].double().abs().max().item()
    torch.testing.assert_close(
        grad[True].double(),
        grad[False].double(),
        rtol=TOLERANCE[dtype]["rtol"] * 4,
        atol=TOLERANCE[dtype]["atol"] * 4 * scale,
    )


@pytest.mark.cuda
@pytest.mark.parametrize("channels", [128, 132])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=str)
@pytest.mark.parametrize("mode", MODES)
def test_cuda_backward_sums_runs_of_points_on_the_same_cells(dtype, mode, channels):
    # The float4 backward sums a run of consecutive points on the same cells in registers
    # before its atomics (runs cut at every 16th point, at a change of cell or frame, and
    # around skipped points). Points here come in runs of 1 to 40 in one cell quadrant, with
    # frame changes inside runs, points off the grid, NaN positions and out-of-range frames
    # between them: the gradient must be the CPU kernel's to the precision of the sum. 132
    # bf16 channels fill no 8-vector, so they take the float4 atomics on sm_90 (float32 and
    # 128 channels, the owner-computes backward: same points, another kernel).
    b, c, h, w = 3, channels, 24, 32
    g = torch.Generator().manual_seed(5)
    lengths = torch.randint(1, 41, (2_000,), generator=g)
    starts = spread_coords(lengths.numel(), h, w, margin=0.5)
    coords = torch.repeat_interleave(starts, lengths, dim=0)
    n = coords.shape[0]
    coords += (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 0.02  # same quadrant, mostly
    run_frames = torch.randint(0, b, (lengths.numel(),), generator=g)
    frames = torch.repeat_interleave(run_frames, lengths)
    flip = torch.rand(n, generator=g) < 0.02
    frames[flip] = (frames[flip] + 1) % b
    coords[torch.rand(n, generator=g) < 0.01] = float("nan")
    coords[torch.rand(n, generator=g) < 0.01] = -7.0
    frames[torch.rand(n, generator=g) < 0.01] = b  # outside [0, B): no gradient on CUDA
    coords = coords.float()  # both kernels place the taps from the same float32 positions
    upstream = torch.randn(n, c, generator=g).to(dtype)
    keep = frames < b  # the CPU kernel refuses the out-of-range frames: leave them out there
    grad_cpu = torch.ops.pillar_ext.bilinear_gather_backward(
        upstream[keep].double(), coords[keep], frames[keep], [b, c, h, w], mode, True
    )
    grad_cuda = torch.ops.pillar_ext.bilinear_gather_backward(
        upstream.cuda(), coords.cuda(), frames.cuda(), [b, c, h, w], mode, True
    )
    assert grad_cuda.is_contiguous(memory_format=torch.channels_last) and grad_cuda.dtype == dtype
    scale = grad_cpu.abs().max().item()
    torch.testing.assert_close(
        grad_cuda.cpu().double(),
        grad_cpu,
        rtol=TOLERANCE[dtype]["rtol"] * 4,
        atol=TOLERANCE[dtype]["atol"] * 4 * scale,
    )


# The owner-computes CUDA backward: a channels-last gradient whose cells take 16-byte
# vectors is written cell by cell from the points sorted by base cell (no atomics). The
# CPU kernel (float64 sums of the same upstream values) is the oracle; it refuses frames
# outside [0, B), which the CUDA kernel treats as outside the grid, so those points are
# left out on the CPU side.


def backward_cuda_and_cpu(upstream, coords, frames, size, mode, channels_last=True):
    """The CUDA kernel's gradient (for upstream on any device) and the CPU kernel's, in float64."""
    keep = ((frames >= 0) & (frames < size[0])).cpu()
    cpu = torch.ops.pillar_ext.bilinear_gather_backward(
        upstream.cpu()[keep].double(), coords.cpu()[keep], frames.cpu()[keep], size, mode, channels_last
    )
    cuda = torch.ops.pillar_ext.bilinear_gather_backward(
        upstream.cuda(), coords.cuda(), frames.cuda(), size, mode, channels_last
    )
    return cuda, cpu


def assert_close_to_the_sum(got, want, dtype):
    """Equal up to the summation order and one rounding to dtype: at the precision of the sum."""
    assert got.dtype == dtype and got.shape == want.shape
    scale = want.abs().max().item()
    torch.testing.assert_close(
        got.cpu().double(),
        want,
        rtol=TOLERANCE[dtype]["rtol"] * 4,
        atol=TOLERANCE[dtype]["atol"] * 4 * scale,
    )


def edge_coords(h, w):
    """Positions on and around every border, cell edge and centre: bases in row and column -1,
    the last row and column, the outer half-cells (weight 0 or partial), nearest-mode ties."""

    def around(size):
        return [-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 1.5, size - 1.0, size - 0.5, size - 0.25, size, size + 0.25]

    xs, ys = torch.meshgrid(torch.tensor(around(w)), torch.tensor(around(h)), indexing="ij")
    return torch.stack([xs.flatten(), ys.flatten()], dim=1)


def owner_computes_points(b, h, w, n, g):
    """n random points over the grid and a margin, then the edge positions in every frame,
    non-finite, off-grid and far positions, frames outside [0, B), and 2,000 points in one
    cell (1,000 on one position, 1,000 spread over the cell, over four bases)."""
    coords = [spread_coords(n, h, w)]
    frames = [torch.randint(0, b, (n,), generator=g)]
    edges = edge_coords(h, w)
    for frame in range(b):
        coords.append(edges)
        frames.append(torch.full((edges.shape[0],), frame))
    odd = torch.tensor(
        [[float("nan"), 1.0], [1.0, float("nan")], [float("inf"), 2.0], [-4.0, -4.0], [1e30, 1.0], [2.0, -1e30]]
    )
    coords.append(odd)
    frames.append(torch.zeros(odd.shape[0], dtype=torch.long))
    outside = spread_coords(30, h, w, margin=0)
    coords.append(outside)
    frames.append(torch.tensor([b, -1, 1000]).repeat(10))
    pile = torch.tensor([2.5, 1.5]).expand(1000, 2)
    spread = torch.tensor([2.0, 1.0]) + torch.rand(1000, 2, generator=g, dtype=torch.float64)
    coords += [pile, spread]
    frames += [torch.full((1000,), b - 1), torch.full((1000,), b - 1)]
    coords, frames = torch.cat(coords), torch.cat(frames)
    shuffle = torch.randperm(coords.shape[0], generator=g)  # the pile's points are not consecutive
    return coords[shuffle], frames[shuffle]


@pytest.mark.cuda
@pytest.mark.parametrize("channels", [8, 128, 384])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_cuda_owner_computes_backward_matches_cpu(dtype, mode, channels):
    b, h, w = 3, 17, 23
    g = torch.Generator().manual_seed(channels)
    coords, frames = owner_computes_points(b, h, w, 10_000, g)
    coords = coords.to(torch.float64 if dtype == torch.float64 else torch.float32)
    upstream = torch.randn(coords.shape[0], channels, generator=g).to(dtype)
    grad, want = backward_cuda_and_cpu(upstream, coords, frames, [b, channels, h, w], mode)
    assert grad.is_contiguous(memory_format=torch.channels_last)
    assert want.abs().sum() > 0
    assert_close_to_the_sum(grad, want, dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("coord_dtype", [torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_cuda_owner_computes_backward_edges(dtype, coord_dtype, mode):
    # Only the edge positions (no random ones), in frames given as int32 or int64: every
    # cell on the border receives from bases -1 and from the last row and column.
    b, c, h, w = 2, 8, 5, 6
    edges = edge_coords(h, w)
    coords = torch.cat([edges, edges, torch.tensor([[float("nan"), 0.5], [-4.0, 2.0]])]).to(coord_dtype)
    n = coords.shape[0]
    frames = torch.cat([torch.zeros(edges.shape[0]), torch.ones(edges.shape[0]), torch.tensor([0, 2])]).long()
    upstream = torch.randn(n, c).to(dtype)
    for index_dtype in (torch.int64, torch.int32):
        grad, want = backward_cuda_and_cpu(upstream, coords, frames.to(index_dtype), [b, c, h, w], mode)
        assert want[:, :, [0, -1]].abs().sum() > 0 and want[:, :, :, [0, -1]].abs().sum() > 0
        assert_close_to_the_sum(grad, want, dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=str)
@pytest.mark.parametrize("mode", MODES)
def test_cuda_owner_computes_backward_empty_and_untapped(dtype, mode):
    b, c, h, w = 2, 16, 4, 5
    none = torch.ops.pillar_ext.bilinear_gather_backward(
        torch.zeros(0, c, dtype=dtype, device="cuda"),
        torch.zeros(0, 2, device="cuda"),
        torch.zeros(0, dtype=torch.long, device="cuda"),
        [b, c, h, w],
        mode,
        True,
    )
    assert none.dtype == dtype and none.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(none.cpu(), torch.zeros(b, c, h, w, dtype=dtype))
    # Points that tap nothing (off the grid, NaN, frames outside): every key is the no-tap one.
    coords = torch.tensor([[-4.0, 1.0], [float("nan"), 1.0], [w + 1.0, 2.0], [2.0, 2.0], [2.0, 2.0]])
    frames = torch.tensor([0, 1, 1, b, -1])
    upstream = torch.randn(5, c).to(dtype)
    grad, want = backward_cuda_and_cpu(upstream, coords, frames, [b, c, h, w], mode)
    assert torch.equal(want, torch.zeros_like(want))
    assert torch.equal(grad.cpu(), torch.zeros(b, c, h, w, dtype=dtype))


def cuda_kernel_names(fn):
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        fn()
        torch.cuda.synchronize()
    return [event.key for event in prof.key_averages()]


@pytest.mark.cuda
@pytest.mark.parametrize(
    "dtype, channels, channels_last, misaligned, owner",
    [
        (torch.bfloat16, 128, True, False, True),
        (torch.float64, 2, True, False, True),
        (torch.bfloat16, 36, True, False, False),  # 36 channels fill no 8-vector
        (torch.float32, 6, True, False, False),  # nor 6 a 4-vector
        (torch.bfloat16, 128, False, False, False),  # a contiguous gradient
        (torch.float32, 128, True, True, False),  # grad_out rows off 16-byte boundaries
    ],
    ids=["bf16-128", "f64-2", "bf16-36", "f32-6", "bf16-128-contiguous", "f32-128-misaligned"],
)
def test_cuda_backward_takes_owner_computes_only_where_it_applies(dtype, channels, channels_last, misaligned, owner):
    # Where it does not apply the atomic kernels run; both must give the CPU kernel's sums.
    b, h, w = 2, 12, 10
    g = torch.Generator().manual_seed(3)
    coords, frames = owner_computes_points(b, h, w, 3_000, g)
    coords = coords.float()
    n = coords.shape[0]
    storage = torch.randn(n * channels + 8, generator=g).to(dtype).cuda()
    upstream = storage[1 : n * channels + 1] if misaligned else storage[: n * channels]
    upstream = upstream.view(n, channels)
    assert (upstream.data_ptr() % 16 != 0) == misaligned
    size = [b, channels, h, w]
    result = {}

    def call():
        result["grad"] = torch.ops.pillar_ext.bilinear_gather_backward(
            upstream, coords.cuda(), frames.cuda(), size, "bilinear", channels_last
        )

    names = cuda_kernel_names(call)
    assert any("gather_backward_cell_kernel" in name for name in names) == owner, names
    _, want = backward_cuda_and_cpu(upstream, coords, frames, size, "bilinear", channels_last)
    grad = result["grad"]
    assert grad.is_contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    assert_close_to_the_sum(grad, want, dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("mode", MODES)
def test_cuda_owner_computes_backward_is_deterministic(dtype, mode):
    # Many points on few cells, in shuffled order: atomics would sum them in varying order;
    # the sorted (stable) order is fixed, so two calls agree bit for bit.
    b, c, h, w = 2, 64, 6, 7
    g = torch.Generator().manual_seed(11)
    coords = (torch.tensor([3.0, 2.0]) + torch.rand(200_000, 2, generator=g, dtype=torch.float64) * 2).float().cuda()
    frames = torch.randint(0, b, (200_000,), generator=g).cuda()
    upstream = torch.randn(200_000, c, generator=g).to(dtype).cuda()
    args = (coords, frames, [b, c, h, w], mode, True)
    first = torch.ops.pillar_ext.bilinear_gather_backward(upstream, *args)
    second = torch.ops.pillar_ext.bilinear_gather_backward(upstream, *args)
    # (A channels-last grid's bytes: viewed after a contiguous copy, whose last stride is 1.)
    assert torch.equal(first.contiguous().view(torch.uint8), second.contiguous().view(torch.uint8))
    _, want = backward_cuda_and_cpu(upstream, *args)
    assert_close_to_the_sum(first, want, dtype)


@pytest.mark.cuda
@pytest.mark.parametrize("mode", MODES)
def test_cuda_owner_computes_backward_captures_in_a_cuda_graph(mode):
    # The sort's temporary storage comes from the caching allocator on the current stream
    # and nothing is read back to the host, so the backward can be captured and replayed.
    b, c, h, w, n = 2, 32, 20, 24, 5_000
    coords = spread_coords(n, h, w).float().cuda()
    frames = torch.randint(0, b, (n,)).cuda()
    upstream = torch.randn(n, c, device="cuda").to(torch.bfloat16)
    size = [b, c, h, w]
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):  # warm-up off the capture stream, as torch.cuda.graphs asks
        torch.ops.pillar_ext.bilinear_gather_backward(upstream, coords, frames, size, mode, True)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = torch.ops.pillar_ext.bilinear_gather_backward(upstream, coords, frames, size, mode, True)
    for _ in range(2):  # new points and upstream values in the captured tensors, replayed
        coords.copy_(spread_coords(n, h, w).float())
        frames.copy_(torch.randint(0, b, (n,)))
        upstream.copy_(torch.randn(n, c).to(torch.bfloat16))
        graph.replay()
        eager = torch.ops.pillar_ext.bilinear_gather_backward(upstream, coords, frames, size, mode, True)
        assert torch.equal(captured.contiguous().view(torch.uint8), eager.contiguous().view(torch.uint8))
        _, want = backward_cuda_and_cpu(upstream, coords, frames, size, mode)
        assert_close_to_the_sum(captured, want, torch.bfloat16)


def waymo_like_frames(b, h, w, points_per_frame, g):
    """Points of b frames by azimuth, dense near the sensor at the grid's centre and thinning
    with range (log-uniform from 2 m to 75 m, in 0.32 m cells): Waymo's 150,000 points a
    frame, hundreds to a pillar near the sensor, most cells far out empty."""
    coords = []
    for _ in range(b):
        azimuth = torch.sort(torch.rand(points_per_frame, generator=g, dtype=torch.float64) * 2 * torch.pi).values
        log_range = torch.rand(points_per_frame, generator=g, dtype=torch.float64) * math.log(75 / 2)
        radius = torch.exp(log_range) * (2 / 0.32)
        coords.append(torch.stack([w / 2 + radius * torch.cos(azimuth), h / 2 + radius * torch.sin(azimuth)], dim=1))
    return torch.cat(coords).float(), torch.arange(b).repeat_interleave(points_per_frame)


@pytest.mark.slow
@pytest.mark.cuda
def test_cuda_owner_computes_backward_at_waymo_scale():
    # Batch 8 on a 512 x 512 canvas with 128 bf16 channels, 1.2M points: the training step's
    # size (a 22-bit sort, 2.1M keys, pillars of hundreds of points).
    b, c, h, w = 8, 128, 512, 512
    g = torch.Generator().manual_seed(8)
    coords, frames = waymo_like_frames(b, h, w, 150_000, g)
    upstream = torch.randn(coords.shape[0], c, generator=g).to(torch.bfloat16)
    grad, want = backward_cuda_and_cpu(upstream, coords, frames, [b, c, h, w], "bilinear")
    assert grad.is_contiguous(memory_format=torch.channels_last)
    assert_close_to_the_sum(grad, want, torch.bfloat16)
