"""bilinear_gather: the compiled kernels against grid_sample (the oracle) and the reference,
edge cases, gradients, registration (opcheck), torch.compile, autocast and argument errors."""

from __future__ import annotations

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
    # A channels-last grid whose channels fill 16-byte vectors takes the vector forward (and,
    # on sm_90, the float4 atomics of the backward); the same values laid out contiguously,
    # or one channel into their storage (misaligned), take the one-channel kernels. 36
    # channels fill no bf16 / fp16 vector: those fall back too. The forward computes each
    # channel in the same order either way, so it must agree bit for bit; the backward's
    # sums are in atomic order, so to the precision of the sum.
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
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=str)
@pytest.mark.parametrize("mode", MODES)
def test_cuda_backward_sums_runs_of_points_on_the_same_cells(dtype, mode):
    # The float4 backward sums a run of consecutive points on the same cells in registers
    # before its atomics (runs cut at every 16th point, at a change of cell or frame, and
    # around skipped points). Points here come in runs of 1 to 40 in one cell quadrant, with
    # frame changes inside runs, points off the grid, NaN positions and out-of-range frames
    # between them: the gradient must be the CPU kernel's to the precision of the sum.
    b, c, h, w = 3, 128, 24, 32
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
