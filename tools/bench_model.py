"""Benchmarks PillarOD models: inference latency and FPS, time per stage, training step time,
peak memory, FLOPs per frame and the floor they imply.

    python tools/bench_model.py --device cuda --json bench_model.json       # waymo_vehicle + waymo_pedestrian
    python tools/bench_model.py --device cpu --preset synthetic_tiny --iters 2

Inputs are frames of each preset's own dataset config (the Waymo presets use the Waymo-like
synthetic sensor: about 180k points a frame), batch 1, rotated among ``--frames`` frames so
that repeated runs do not measure the cache. For every preset:

- inference (model + decoding + NMS) in float32 and in bf16 autocast, channels-last, on
  each frame path (``path``): ``eager`` (the default), ``compiled`` (``torch.compile`` of
  the dense networks: view CNNs, backbone, heads), ``static`` (the static-shape path of
  ``Detector(capacity=...)``: masked forward, padded decoding, no host synchronisation
  until the detections are unpadded) and, on CUDA, ``graph`` (that path replayed as one
  CUDA graph) and ``cgraph`` (the path compiled as one ``torch.compile`` graph, then
  replayed as a CUDA graph): median latency (CUDA events on the GPU), frames per second, peak memory;
- time per stage in eager float32 and bf16 (decoration, point MLPs, scatter, view CNNs,
  gather, backbone, heads, decoding with NMS).
- one training step (forward, targets, loss, backward, Adam) at ``--train-batch`` frames in
  the preset's mixed precision: median time and peak memory (``max_memory_allocated``);
- with ``--profile FILE``, the operators and kernels of 3 frames of every path and dtype
  by device time (``torch.profiler``), appended to FILE, after every timing (a profiled
  process launches kernels more slowly afterwards);
- FLOPs per frame (``torch.utils.flop_counter``: convolutions and matrix products) and the
  floor: FLOPs over the matrix rate measured here in the same dtype, and how far the
  measured latency is from it.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import traceback
from datetime import date

import torch
import yaml
from torch.utils.flop_counter import FlopCounterMode, addmm_flop, flop_registry, register_flop_formula

import pillar_ext
from pillar_od.config import load_config
from pillar_od.data.build import build_dataset
from pillar_od.data.frame import collate
from pillar_od.devices import autocast_dtype
from pillar_od.inference import StaticFrames, check_compile_options, unmasked_concat_options
from pillar_od.model import PillarOD
from pillar_od.model.folding import fold_batch_norms
from pillar_od.model.pointnet import VALUES_ONLY_DEVICES
from pillar_od.profiling import StageTimer, median_ms, profile_to_file, sync
from pillar_od.task import build_task

DTYPES = {"fp32": None, "bf16": torch.bfloat16}

# torch's FLOP counter knows addmm but not its in-place form, which the view CNNs' split
# linear layer uses (pillar_od.model.layers.cell_linear): without this the frame's FLOPs,
# and so its floor, read 3% low (1,032 against 1,066 GFLOP on 2026-12-24).
if torch.ops.aten.addmm_ not in flop_registry:

    @register_flop_formula(torch.ops.aten.addmm_)
    def _addmm_inplace_flop(self_shape, a_shape, b_shape, out_shape=None, **kwargs) -> int:
        return addmm_flop(self_shape, a_shape, b_shape)


def peak_memory_mb(device: torch.device, fn) -> float | None:
    if device.type != "cuda":
        return None
    sync(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    sync(device)
    return torch.cuda.max_memory_allocated(device) / 2**20


def matmul_tflops(device: torch.device, dtype: torch.dtype) -> float:
    """Measured dense matrix-product rate (TFLOP/s) of ``dtype`` on ``device``."""
    n = 8192 if device.type == "cuda" else 1024
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    ms = median_ms(lambda k: a @ b, device, 1, 3, 10)
    return 2 * n**3 / (ms * 1e-3) / 1e12


def bench_preset(preset: str, args, device: torch.device) -> dict:
    cfg = load_config(preset, args.set)
    m = cfg.model
    task = build_task(cfg)
    frames = [build_dataset(cfg.data, "val")[i] for i in range(args.frames)]
    inputs = [(f.points.to(device), torch.zeros(f.points.shape[0], dtype=torch.int64, device=device)) for f in frames]
    mean_points = statistics.mean(f.points.shape[0] for f in frames)
    torch.manual_seed(0)
    model = PillarOD(m).to(device, memory_format=torch.channels_last).eval()
    result = {"preset": preset, "points_per_frame": mean_points, "inference": [], "stages": {}, "train": None}

    def infer(net, dtype):
        def run(k):
            points, batch = inputs[k]
            with torch.no_grad(), torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
                output = net(points, batch, 1)
            task.predict(output)

        return run

    # FLOPs of one forward pass (convolutions and matrix products).
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(*inputs[0], 1)
    flops = counter.get_total_flops()
    result["gflops_per_frame"] = flops / 1e9
    if args.fold_batch_norm:
        # Every inference path then runs the folded model, as Detector does by default (the
        # training row has its own). Its FLOPs are the ones counted above: the counter does
        # not see into the fused operator, and folding changes no product.
        model = fold_batch_norms(model).to(memory_format=torch.channels_last)

    def static(dtype, cuda_graph: bool, compile_frame: bool = False):
        # One runner per dtype: a CUDA graph bakes the autocast dtype in.
        capacity = max(points.shape[0] for points, _ in inputs)
        width = 3 + m.point_features
        options = args.inductor if compile_frame else None
        runner = StaticFrames(model, task, capacity, width, 1, device, cuda_graph, compile_frame, options)

        def run(k):
            with torch.no_grad(), torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
                runner([inputs[k][0]]).frames()

        return run

    rates = {}  # measured matrix rate per dtype, TFLOP/s
    variants = [("eager", lambda dtype: infer(model, dtype))]
    if args.compile:
        compiled_model = copy.deepcopy(model).compile_dense()  # the point side stays eager
        variants.append(("compiled", lambda dtype: infer(compiled_model, dtype)))
    if args.static:
        variants.append(("static", lambda dtype: static(dtype, cuda_graph=False)))
        if device.type == "cuda":
            variants.append(("graph", lambda dtype: static(dtype, cuda_graph=True)))
            if args.compile:
                variants.append(("cgraph", lambda dtype: static(dtype, cuda_graph=True, compile_frame=True)))
    variants = [(path, make_run) for path, make_run in variants if args.paths is None or path in args.paths]
    to_profile = []  # (label, run): profiled after every timing (see below)
    for path, make_run in variants:
        for dtype_name in args.dtypes:
            dtype = DTYPES[dtype_name]
            try:
                run = make_run(dtype)
                ms = median_ms(run, device, len(inputs), args.warmup, args.iters)
            except Exception as exc:  # one broken path must not cost the other rows of a GPU job
                traceback.print_exc()
                print(f"  FAILED {preset} {path} {dtype_name}: {type(exc).__name__}: {exc}", flush=True)
                result["inference"].append({"dtype": dtype_name, "path": path, "error": f"{type(exc).__name__}: {exc}"})
                continue
            if dtype_name not in rates:
                rates[dtype_name] = matmul_tflops(device, dtype or torch.float32)
            rate = rates[dtype_name]
            floor_ms = flops / (rate * 1e12) * 1e3
            result["inference"].append(
                {
                    "dtype": dtype_name,
                    "path": path,
                    "compiled": path == "compiled",
                    "latency_ms": ms,
                    "fps": 1e3 / ms,
                    "peak_memory_mb": peak_memory_mb(device, lambda run=run: run(0)),
                    "matmul_tflops": rate,
                    "floor_ms": floor_ms,
                    "x_floor": ms / floor_ms,
                }
            )
            # As measured, so that a job stopped by its time limit still shows what ran.
            print(f"  measured {preset} {path} {dtype_name}: {ms:.2f} ms", flush=True)
            to_profile.append((f"{preset} {path} {dtype_name}", run))

    for dtype_name in args.dtypes:
        dtype = DTYPES[dtype_name]
        timer = StageTimer(device)

        def staged(k, timer=timer, dtype=dtype):
            points, batch = inputs[k]
            with torch.no_grad(), torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
                output = model(points, batch, 1, timer=timer)
            with timer.section("decode_nms"):
                task.predict(output)

        for k in range(args.warmup):
            staged(k % len(inputs))
        sync(device)
        timer.reset()
        for k in range(args.iters):
            staged(k % len(inputs))
        result["stages"][dtype_name] = {name: ms / args.iters for name, ms in timer.milliseconds().items()}

    # One training step at --train-batch frames, in the preset's mixed precision.
    train_model = PillarOD(m).to(device, memory_format=torch.channels_last).train()
    optimizer = torch.optim.Adam(train_model.parameters(), lr=1e-4)
    amp = autocast_dtype(cfg.train.amp, device)
    scaler = torch.amp.GradScaler(device.type, enabled=amp == torch.float16)
    batches = [
        collate([frames[(k + j) % len(frames)] for j in range(args.train_batch)]).to(device) for k in range(len(frames))
    ]

    def train_step(k):
        batch = batches[k]
        with torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
            output = train_model(batch.points, batch.point_batch, batch.batch_size)
        loss = task.loss(output, batch)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss.total).backward()
        scaler.step(optimizer)
        scaler.update()

    step_ms = median_ms(train_step, device, len(batches), args.warmup, args.iters)
    result["train"] = {
        "batch": args.train_batch,
        "dtype": str(amp).replace("torch.", "") if amp else "fp32",
        "step_ms": step_ms,
        "frames_per_s": args.train_batch * 1e3 / step_ms,
        "peak_memory_mb": peak_memory_mb(device, lambda: train_step(0)),
    }
    # Last, after every timing: once torch.profiler has traced CUDA, the process's later
    # kernel launches are slower (the H200 job of 2026-12-23 timed the eager bf16 frame at
    # 22.6 ms after profiling the fp32 one, 9.5 ms without). Kernels replayed from a CUDA
    # graph are traced too (CUPTI), host gaps are not.
    if args.profile:
        for label, run in to_profile:
            profile_to_file(lambda k, run=run: run(k % len(inputs)), 3, device, args.profile, label)
    return result


def print_report(results: list[dict], header: str) -> None:
    print(header)
    for r in results:
        print(
            f"\n## {r['preset']}: {r['points_per_frame']:.0f} points/frame, {r['gflops_per_frame']:.1f} GFLOP/frame (forward)"
        )
        print(f"{'dtype':<6} {'path':<9} {'latency ms':>11} {'FPS':>8} {'peak MB':>9} {'floor ms':>9} {'x floor':>8}")
        for row in r["inference"]:
            if "error" in row:
                print(f"{row['dtype']:<6} {row['path']:<9} FAILED: {row['error']}")
                continue
            mem = f"{row['peak_memory_mb']:.0f}" if row["peak_memory_mb"] is not None else "-"
            print(
                f"{row['dtype']:<6} {row['path']:<9} {row['latency_ms']:>11.2f} {row['fps']:>8.1f} {mem:>9} "
                f"{row['floor_ms']:>9.3f} {row['x_floor']:>8.1f}"
            )
        for dtype, stages in r["stages"].items():
            print(f"stages ({dtype}, eager, ms): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
        t = r["train"]
        mem = f"{t['peak_memory_mb']:.0f} MB" if t["peak_memory_mb"] is not None else "-"
        print(
            f"training step (batch {t['batch']}, {t['dtype']}): {t['step_ms']:.1f} ms, {t['frames_per_s']:.1f} frames/s, peak {mem}"
        )


def parse_inductor_options(items: list[str]) -> dict | None:
    """``--inductor KEY=VALUE`` items as a dict (values read as YAML scalars: 0, 1.5, true,
    a string); None when there are none. Raises ValueError for an item without ``=``."""
    if not items:
        return None
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"expected KEY=VALUE, got {item!r}")
        options[key.strip()] = yaml.safe_load(value)
    return options


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--preset", nargs="+", default=["waymo_vehicle", "waymo_pedestrian"], help="presets to measure")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override for every preset"
    )
    parser.add_argument("--dtypes", nargs="+", choices=sorted(DTYPES), default=["fp32", "bf16"])
    parser.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also time torch.compile (default: on CUDA)",
    )
    parser.add_argument(
        "--static",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also time the static-shape frame path (and its CUDA graph on CUDA)",
    )
    parser.add_argument(
        "--paths",
        nargs="+",
        choices=["eager", "compiled", "static", "graph", "cgraph"],
        help="frame paths to time (default: every one this device and --compile/--static allow)",
    )
    parser.add_argument("--frames", type=int, default=3, help="distinct input frames to rotate among")
    parser.add_argument("--iters", type=int, default=30, help="timed repetitions")
    parser.add_argument("--warmup", type=int, default=None, help="untimed repetitions first (default: min(10, iters))")
    parser.add_argument("--train-batch", type=int, default=2, help="frames per training step")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument(
        "--profile", help="append torch.profiler tables of 3 frames of every path and dtype to this file"
    )
    parser.add_argument(
        "--inductor",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an Inductor option for the compiled frame (cgraph), e.g. max_pointwise_cat_inputs=0; repeatable",
    )
    parser.add_argument(
        "--unmasked-concat",
        action="store_true",
        help="compile the frame with pillar_od.inference.unmasked_concat_options() (on top of --inductor)",
    )
    parser.add_argument(
        "--scatter-values-only",
        choices=["default", "on", "off"],
        default="default",
        help="inference scatters without argmax (pillar_ext.scatter_max_values) on this device: "
        "'default' keeps the model's choice (pillar_od.model.pointnet.VALUES_ONLY_DEVICES)",
    )
    parser.add_argument(
        "--fold-batch-norm",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="time the model with its BatchNorms folded into the convolutions, as Detector does by "
        "default (pillar_od.model.folding.fold_batch_norms); --no-fold-batch-norm: unfolded",
    )
    args = parser.parse_args(argv)
    try:
        options = parse_inductor_options(args.inductor)
        if args.unmasked_concat:
            options = {**unmasked_concat_options(), **(options or {})}
        args.inductor = check_compile_options(options, compile_frame=True)
    except ValueError as exc:
        parser.error(f"--inductor: {exc}")
    device = torch.device(args.device)
    model_choice = set(VALUES_ONLY_DEVICES)
    if args.scatter_values_only == "on":
        VALUES_ONLY_DEVICES.add(device.type)
    elif args.scatter_values_only == "off":
        VALUES_ONLY_DEVICES.discard(device.type)
    try:
        return _run(args, device)
    finally:  # main() is also called in-process (tests): leave the model's choice as it was
        VALUES_ONLY_DEVICES.clear()
        VALUES_ONLY_DEVICES.update(model_choice)


def _run(args: argparse.Namespace, device: torch.device) -> int:
    """Times every preset of ``args`` on ``device`` and reports (see the module docstring)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.compile is None:
        args.compile = device.type == "cuda"
    if args.warmup is None:
        args.warmup = min(10, args.iters)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    header = (
        f"# bench_model {date.today()} on {name}, torch {torch.__version__}, ops: {pillar_ext.compiled_ops_status()}"
        f", values-only scatter on: {sorted(VALUES_ONLY_DEVICES) or 'none'}"
        f", compiled-frame Inductor options: {args.inductor or 'default'}"
        f", BatchNorm folded: {'yes' if args.fold_batch_norm else 'no'}"
    )
    results = [bench_preset(p, args, device) for p in args.preset]
    print_report(results, header)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"header": header, "device": name, "torch": torch.__version__, "results": results}, f, indent=1)
        print(f"\nwrote {args.json}")
    return 1 if any("error" in row for r in results for row in r["inference"]) else 0


if __name__ == "__main__":
    raise SystemExit(main())
