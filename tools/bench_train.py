"""Training throughput of the real training step (``pillar_od.training.train_step``: forward,
targets, loss, backward, clipping, Adam, schedule, EMA), and what feeds it.

    python tools/bench_train.py --device cuda                         # waymo_vehicle, batch 2
    python tools/bench_train.py --preset ablation_vehicle --batch 4
    python tools/bench_train.py --device cuda --profile prof.txt      # + torch.profiler tables
    python tools/bench_train.py --loader                              # + the DataLoader's pace
    python tools/bench_train.py --variant compiled train.compile=true --variant b4 train.batch_size=4

Reports per preset: milliseconds per step (median of ``--iters``), frames/s, peak device
memory (allocated, and reserved by the caching allocator: the latter counts CUDA graphs'
pools, which ``train.compile_mode=reduce-overhead`` allocates in), and with ``--profile``
the operators by device and by host time plus the host
synchronisations per step (``aten::_local_scalar_dense``: ``.item()``/``bool(tensor)``;
``aten::nonzero``; ``cudaStreamSynchronize``), which stall the CPU until the GPU has caught
up and leave the GPU idle while the next kernels are queued. ``--loader`` times the
preset's own DataLoader (workers, augmentation, collation) on this machine's cores.
``--variant NAME KEY=VALUE...`` adds a row per preset with those overrides on top of
``--set`` (after the plain row, in the same process), to compare options in one job.

The step runs on pre-collated batches of synthetic frames without augmentation, so it
measures the device path alone. Run it from another checkout (``PYTHONPATH=<tree>``) to
compare two versions of the training code in one job.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import time
from pathlib import Path

import torch

# After PYTHONPATH: a tree named there (the code to compare) wins over this checkout.
sys.path.append(str(Path(__file__).resolve().parents[1]))

from pillar_od import training
from pillar_od.config import load_config
from pillar_od.data.build import build_dataset
from pillar_od.data.frame import collate
from pillar_od.devices import autocast_dtype
from pillar_od.distributed import DistInfo
from pillar_od.profiling import sync

SYNC_EVENTS = ("aten::_local_scalar_dense", "aten::nonzero", "cudaStreamSynchronize", "cudaDeviceSynchronize")


def variant_overrides(args, variant: tuple[str, list[str]]) -> list[str]:
    """``--batch``, then ``--set``, then the variant's own overrides."""
    overrides = [f"train.batch_size={args.batch}", *args.set] if args.batch else list(args.set)
    return overrides + variant[1]


def training_step(preset: str, args, device: torch.device, variant: tuple[str, list[str]]):
    """The preset's (config, amp dtype, frames, training step ``step(k)``) on pre-collated batches."""
    cfg = load_config(preset, variant_overrides(args, variant))
    amp = autocast_dtype(cfg.train.amp, device)
    val = build_dataset(cfg.data, "val")  # no augmentation: the same batches for every version
    frames = [val[i] for i in range(min(args.frames, len(val)))]
    b = cfg.train.batch_size
    # The training loader's collate: with the targets and the crop when its workers do them
    # (train.targets_in_loader, train.crop_in_loader), so the step is the one training
    # runs. An older tree (a baseline) has only the plain collate.
    collate_fn = getattr(training, "training_collate", lambda cfg: collate)(cfg)
    batches = [collate_fn([frames[(k + j) % len(frames)] for j in range(b)]) for k in range(len(frames))]
    if device.type == "cuda":
        batches = [x.pin_memory() for x in batches]
    state = training.build_state(cfg, DistInfo(device=device), 10_000, amp)
    state.model.train()
    # As the training loop moves batches: one step ahead on a side stream (an older tree,
    # a baseline, moves each in its step).
    prefetch = getattr(training, "device_prefetch", None)
    cycled = (batches[k % len(batches)] for k in itertools.count())
    ahead = prefetch(cycled, device) if prefetch is not None else cycled

    def step(k: int) -> None:
        training.train_step(state, next(ahead), cfg, device, amp)

    return cfg, amp, frames, step


def bench_preset(preset: str, args, device: torch.device, variant: tuple[str, list[str]] = ("", [])) -> dict:
    """Times ``--iters`` steps of the preset with the variant's overrides (no profiling: see
    :func:`profile_steps`)."""
    cfg, amp, frames, step = training_step(preset, args, device, variant)
    b = cfg.train.batch_size
    for k in range(args.warmup):
        step(k)
    sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for k in range(args.iters):
        start = time.perf_counter()
        step(k)
        sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    step_ms = statistics.median(times)
    result = {
        "preset": preset,
        "variant": variant[0],
        "overrides": variant_overrides(args, variant),
        "batch": b,
        "dtype": str(amp).replace("torch.", "") if amp else "fp32",
        "points_per_frame": sum(f.points.shape[0] for f in frames) / len(frames),
        "step_ms": step_ms,
        "frames_per_s": b * 1e3 / step_ms,
        "peak_memory_mb": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
        # What the caching allocator held at most, CUDA graphs' private pools included. A
        # replay allocates nothing: its tensors live in the pool that the warm-up's recording
        # reserved, so allocated memory probably misses them (reduce-overhead read 3.1 GB
        # allocated against eager's 7.8 on 2026-12-24).
        "peak_reserved_mb": torch.cuda.max_memory_reserved(device) / 2**20 if device.type == "cuda" else None,
    }
    if args.loader:
        result["loader_frames_per_s"] = loader_pace(cfg, device, args.loader_batches)
    return result


def profile_steps(preset: str, args, device: torch.device, variant: tuple[str, list[str]]) -> dict:
    """``--profile-steps`` steps of a fresh training state under torch.profiler: tables to
    ``--profile`` (appended) and the host synchronisations per step. Run after every timing:
    once the profiler has traced CUDA, the process launches kernels more slowly."""
    # Imported here: a baseline tree timed without --profile may predate the helper.
    from pillar_od.profiling import profile_to_file

    label = f"{preset} {variant[0]}".strip()
    _, _, _, step = training_step(preset, args, device, variant)
    for k in range(max(args.warmup, 1)):
        step(k)
    trace = None
    if args.profile_trace:
        Path(args.profile_trace).mkdir(parents=True, exist_ok=True)
        trace = str(Path(args.profile_trace) / (label.replace(" ", "_") + ".json.gz"))
    averages = profile_to_file(step, args.profile_steps, device, args.profile, label, args.profile_rows, trace)
    counts = {e.key: e.count / args.profile_steps for e in averages if e.key in SYNC_EVENTS}
    with open(args.profile, "a") as handle:
        handle.write(f"{label}: host synchronisations per step {json.dumps(counts)}\n\n")
    return {"syncs_per_step": counts}


def loader_pace(cfg, device: torch.device, batches: int) -> float:
    """Frames/s the preset's training DataLoader delivers on this machine (after its first batch)."""
    data = training.build_data(cfg, DistInfo(device=device))
    loader = iter(data.loader)
    next(loader)
    start, frames = time.perf_counter(), 0
    for _ in range(batches):
        frames += next(loader).batch_size
    return frames / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--preset", nargs="+", default=["waymo_vehicle"], help="presets to measure")
    parser.add_argument("--batch", type=int, help="frames per step (default: the preset's train.batch_size)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    parser.add_argument("--frames", type=int, default=4, help="distinct frames to rotate among")
    parser.add_argument("--iters", type=int, default=20, help="timed steps")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    parser.add_argument("--profile", help="append torch.profiler tables here")
    parser.add_argument("--profile-steps", type=int, default=5)
    parser.add_argument("--profile-rows", type=int, default=25)
    parser.add_argument(
        "--profile-trace",
        metavar="DIR",
        help="with --profile: also record input shapes, write each profile's Chrome trace here "
        "(LABEL.json.gz) and add to --profile which operator or CUDA graph launched each kernel",
    )
    parser.add_argument(
        "--profile-variants",
        nargs="+",
        metavar="NAME",
        help="profile only these variants ('plain' for the row without overrides); default: every row "
        "(each profile builds, and compiles, its training state again)",
    )
    parser.add_argument("--loader", action="store_true", help="also time the preset's DataLoader")
    parser.add_argument("--loader-batches", type=int, default=20)
    parser.add_argument(
        "--variant",
        action="append",
        nargs="+",
        default=[],
        metavar="NAME KEY=VALUE",
        help="a further row per preset: a name, then config overrides (repeatable)",
    )
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    if args.profile_trace and not args.profile:
        parser.error("--profile-trace adds to the --profile file: give --profile too")
    if min(args.frames, args.iters, args.profile_steps, args.loader_batches) < 1 or args.warmup < 0:
        parser.error("--frames, --iters, --profile-steps and --loader-batches must be positive, --warmup >= 0")
    variants: list[tuple[str, list[str]]] = [("", [])]
    for spec in args.variant:
        if len(spec) < 2 or "=" in spec[0] or not all("=" in item for item in spec[1:]):
            parser.error(f"--variant takes a name and then KEY=VALUE overrides, got {' '.join(spec)!r}")
        variants.append((spec[0], spec[1:]))
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"# training step, {name}, torch {torch.__version__}, code from {Path(training.__file__).parents[1]}")
    measured = []  # (preset, variant, result), in the order timed
    for preset in args.preset:
        for variant in variants:
            r = bench_preset(preset, args, device, variant)
            measured.append((preset, variant, r))
            mem = "-"
            if r["peak_memory_mb"] is not None:
                mem = f"{r['peak_memory_mb']:.0f} MB (reserved {r['peak_reserved_mb']:.0f} MB)"
            label = f"{preset} [{variant[0]}: {' '.join(variant[1])}]" if variant[0] else preset
            line = (
                f"{label}: batch {r['batch']} {r['dtype']}, {r['points_per_frame']:.0f} points/frame: "
                f"{r['step_ms']:.1f} ms/step, {r['frames_per_s']:.1f} frames/s, peak {mem}"
            )
            if "loader_frames_per_s" in r:
                line += f"; loader {r['loader_frames_per_s']:.1f} frames/s"
            print(line, flush=True)
            if device.type == "cuda":
                torch.cuda.empty_cache()  # the next variant's peak memory starts from its own state
    if args.profile:
        for preset, variant, r in measured:
            if args.profile_variants is not None and (variant[0] or "plain") not in args.profile_variants:
                continue
            r["profile"] = profile_steps(preset, args, device, variant)
            label = f"{preset} [{variant[0]}]" if variant[0] else preset
            print(f"{label}: syncs/step {r['profile']['syncs_per_step']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps([r for _, _, r in measured], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
