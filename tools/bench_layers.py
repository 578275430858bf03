"""Times single dense layers of the vehicle model's training step in two forms, side by side
in one run: the cuDNN convolution the model builds, and a matrix-product form of the same
function (``pillar_od.model.layers``).

    python tools/bench_layers.py --device cuda                  # bf16 autocast and fp32
    python tools/bench_layers.py --device cuda --json layers.json

Why: the training step's profile (docs/benchmarks.md) has a cuDNN weight-gradient kernel
(``sm90_xmma_wgrad_indexed_implicit_gemm``) at about 0.7 ms a call, twice a step, ten times
the others of its name. The layers it can belong to are listed here at the shapes of
``waymo_vehicle`` at batch 2, each timed forward alone and forward + backward (gradients of
the input and the weight), so one run says which it is and what the other form buys.

Rows:
- ``transposed k=s``: ``ConvTranspose2d`` with kernel = stride (the view CNNs' and the
  backbone's upsampling) against :func:`pillar_od.model.layers.patch_upsample`;
- ``1x1 conv``: ``Conv2d`` 1 x 1 (the heads' output layers, the stride-1 upsampling branch)
  against :func:`pillar_od.model.layers.cell_linear`.

Inputs are channels-last, as the model's, and bf16 in the bf16 rows (the model's
activations under autocast; the weights stay float32 parameters that autocast casts).
Times are medians of CUDA events over ``--reps`` runs after ``--warmup``, each run timed
from an idle GPU: for a small layer that includes the host's launches (autocast and the
autograd engine's hand-off). On the H200 of 2026-12-24 every bf16 forward + backward took
0.8-1.0 ms whatever the layer, most likely that. So on CUDA the forward + backward is also given as device
time (``dev``: the profiler's kernel time per run, no host share) with the longest kernel
of the convolution's pass, which names the slow weight-gradient kernel. ``diff`` is the
largest difference of the two forms' outputs relative to the largest output.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import nullcontext
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.append(str(Path(__file__).resolve().parents[1]))

from pillar_od.model.layers import cell_linear, patch_upsample
from pillar_od.profiling import device_description, median_ms

# (name, kind, in channels, out channels, factor, batch, height, width of the input)
CASES = (
    ("bev upsample x4", "transposed", 128, 128, 4, 2, 128, 128),
    ("bev upsample x2", "transposed", 128, 128, 2, 2, 256, 256),
    ("cyv upsample x4", "transposed", 128, 128, 4, 2, 25, 640),
    ("cyv upsample x2", "transposed", 128, 128, 2, 2, 50, 1280),
    ("backbone upsample x2", "transposed", 256, 128, 2, 2, 128, 128),
    ("bev branch 1x1", "1x1", 128, 128, 1, 2, 512, 512),
    ("head cls 1x1", "1x1", 128, 1, 1, 2, 256, 256),
    ("head reg 1x1", "1x1", 128, 8, 1, 2, 256, 256),
)


def layer_forms(kind: str, weight: torch.Tensor):
    """The two forms of one layer: ``(convolution(x), matmul(x))``, same weight, no bias (BN
    follows in the model)."""
    if kind == "transposed":
        k = weight.shape[2]
        return (lambda x: F.conv_transpose2d(x, weight, stride=k)), (lambda x: patch_upsample(x, weight))
    flat = weight.view(weight.shape[0], weight.shape[1])
    return (lambda x: F.conv2d(x, weight)), (lambda x: cell_linear([x], [flat]))


def time_case(case, device, dtype_name: str, warmup: int, reps: int) -> dict:
    name, kind, c_in, c_out, factor, b, h, w = case
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if dtype_name == "bf16" else nullcontext()
    shape = (c_in, c_out, factor, factor) if kind == "transposed" else (c_out, c_in, 1, 1)
    weight = (torch.randn(shape, device=device) * c_in**-0.5).requires_grad_()
    sets = 2
    x_dtype = torch.bfloat16 if dtype_name == "bf16" else torch.float32
    xs = [
        torch.randn(b, c_in, h, w, device=device, dtype=x_dtype).to(memory_format=torch.channels_last).requires_grad_()
        for _ in range(sets)
    ]
    row = {"layer": name, "dtype": dtype_name}
    outs = {}
    for form, fn in zip(("conv", "matmul"), layer_forms(kind, weight)):

        def forward(k: int, fn=fn) -> torch.Tensor:
            with autocast, torch.no_grad():
                return fn(xs[k])

        grad = None

        def train(k: int, fn=fn) -> None:
            # autograd.grad, not backward: accumulating into .grad would add a pass over the
            # input's gradient to every repetition after the first.
            nonlocal grad
            with autocast:
                y = fn(xs[k])
            if grad is None:
                grad = torch.randn_like(y)
            torch.autograd.grad(y, [xs[k], weight], grad)

        row[f"{form}_fwd_ms"] = median_ms(forward, device, sets, warmup, reps)
        row[f"{form}_fwd_bwd_ms"] = median_ms(train, device, sets, warmup, reps)
        if device.type == "cuda":
            row[f"{form}_fwd_bwd_device_ms"], row[f"{form}_fwd_bwd_longest_kernel"] = device_time(train, sets, reps)
        outs[form] = forward(0).float()
    row["diff"] = ((outs["conv"] - outs["matmul"]).abs().max() / outs["conv"].abs().max()).item()
    return row


def device_time(fn, sets: int, runs: int) -> tuple[float, str]:
    """``(milliseconds of kernel time per run of fn(k), "name: us per call" of the kernel
    with the most time)`` over ``runs`` runs under the profiler (CUDA only)."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for k in range(runs):
            fn(k % sets)
        torch.cuda.synchronize()
    kernels = [e for e in prof.key_averages() if e.device_type == DeviceType.CUDA and e.count]
    total_us = sum(e.self_device_time_total for e in kernels)
    longest = max(kernels, key=lambda e: e.self_device_time_total)
    label = f"{longest.key[:70]}: {longest.self_device_time_total / longest.count:.1f} us x {longest.count // runs}"
    return total_us / runs / 1e3, label


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtypes", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    device = torch.device(args.device)
    print(f"device: {device_description(device)}; torch {torch.__version__}; cudnn {torch.backends.cudnn.version()}")
    print("fp32: cuDNN uses TF32 (torch's default), matrix products do not")
    head = f"{'layer':<22} {'dtype':<5} {'conv fwd':>10} {'matmul fwd':>10} {'conv f+b':>10} {'matmul f+b':>10} {'diff':>9}"
    print(head + "\n" + "-" * len(head))
    rows = []
    for dtype_name in args.dtypes:
        for case in CASES:
            r = time_case(case, device, dtype_name, args.warmup, args.reps)
            rows.append(r)
            print(
                f"{r['layer']:<22} {r['dtype']:<5} {r['conv_fwd_ms']:>10.3f} {r['matmul_fwd_ms']:>10.3f} "
                f"{r['conv_fwd_bwd_ms']:>10.3f} {r['matmul_fwd_bwd_ms']:>10.3f} {r['diff']:>9.2e}",
                flush=True,
            )
    if device.type == "cuda":
        print("\nforward + backward, device time per run (ms), and the convolution's longest kernel")
        for r in rows:
            print(
                f"{r['layer']:<22} {r['dtype']:<5} conv {r['conv_fwd_bwd_device_ms']:>7.3f} "
                f"matmul {r['matmul_fwd_bwd_device_ms']:>7.3f}  {r['conv_fwd_bwd_longest_kernel']}"
            )
    if args.json:
        args.json.write_text(json.dumps({"device": device_description(device), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
