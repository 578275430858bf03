"""Timing for benchmarks: CUDA events on the GPU, ``perf_counter`` on the CPU.

    ms = median_ms(lambda k: op(inputs[k]), device, len(inputs), warmup=3, reps=20)

    timer = StageTimer(device)
    with timer.section("backbone"):
        ...
    timer.milliseconds()   # {"backbone": 1.7, ...} summed over sections of the same name

The model takes an optional timer; without one each ``section`` is a no-op, so training
and ``torch.compile`` never see it.
"""

from __future__ import annotations

import bisect
import contextlib
import gzip
import json
import os
import shutil
import statistics
import time
from collections import defaultdict
from collections.abc import Callable

import torch

import pillar_ext


def sync(device: torch.device) -> None:
    """Waits for the work queued on ``device`` (a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn: Callable[[int], object], device: torch.device, sets: int, warmup: int, reps: int) -> float:
    """Median milliseconds of ``fn(k)`` over ``reps`` runs after ``warmup`` runs, ``k`` cycling
    over ``sets`` input sets (so that repeated runs do not measure the cache). On CUDA each
    run is timed with events on the current stream."""
    for k in range(warmup):
        fn(k % sets)
    sync(device)
    times = []
    for k in range(reps):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn(k % sets)
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn(k % sets)
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def profile_to_file(
    fn: Callable[[int], object],
    runs: int,
    device: torch.device,
    path: str,
    label: str,
    rows: int = 25,
    trace: str | None = None,
):
    """Runs ``fn(0) .. fn(runs - 1)`` under ``torch.profiler`` and appends to ``path`` the
    operators and kernels by device time (by host time on the CPU), then by host time,
    under a ``## label`` heading; returns the profiler's ``key_averages()`` (counts and
    times summed over the runs).

    ``trace``: also record input shapes, write the Chrome trace there (gzipped when the
    name ends in ``.gz``) and append :func:`kernel_attribution`'s table: which operator, or
    which CUDA graph replay, launched the device time."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities, record_shapes=trace is not None) as prof:
        for k in range(runs):
            fn(k)
        sync(device)
    averages = prof.key_averages()
    sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    with open(path, "a") as handle:
        handle.write(f"## {label} ({runs} runs)\n\n")
        # Full kernel names: a compiled frame's fused kernels are told apart only by their
        # ends (``triton_poi_fused__native_batch_norm_..._relu_12``).
        handle.write(averages.table(sort_by=sort, row_limit=rows, max_name_column_width=140) + "\n")
        handle.write(averages.table(sort_by="self_cpu_time_total", row_limit=rows) + "\n\n")
    if trace is not None:
        raw = trace[: -len(".gz")] if trace.endswith(".gz") else trace
        prof.export_chrome_trace(raw)
        with open(raw) as handle:
            events = json.load(handle)["traceEvents"]
        if raw != trace:
            with open(raw, "rb") as src, gzip.open(trace, "wb") as dst:
                shutil.copyfileobj(src, dst)
            os.remove(raw)
        with open(path, "a") as handle:
            handle.write(f"### {label}: device time by kernel and launching operator, per run\n\n")
            handle.write(format_attribution(kernel_attribution(events, runs), rows) + "\n\n")
    return averages


DEVICE_EVENT_CATEGORIES = ("kernel", "gpu_memcpy", "gpu_memset")


def kernel_attribution(events: list[dict], runs: int = 1) -> list[tuple[float, float, str, str, str]]:
    """Device time of a Chrome trace (``torch.profiler``'s ``traceEvents``, recorded with
    ``record_shapes``) by (kernel, launching operators, their input shapes), per run:
    ``(ms, launches, kernel, launcher, shapes)`` rows, largest first.

    Each kernel or copy is tied by its correlation id to the runtime call that launched it,
    and that call to the operators that enclose it on its thread: ``launcher`` names the
    runtime call (``cudaGraphLaunch`` for kernels replayed in a CUDA graph, whose
    operators ran when the graph was recorded), then the innermost three operators, outer
    first; ``shapes`` are the innermost ``aten::`` operator's input dimensions. A kernel
    whose launch is not in the trace has launcher ``?``."""
    launches = {}
    ops: dict[object, list[dict]] = defaultdict(list)
    for event in events:
        category = event.get("cat")
        if category == "cuda_runtime" and "correlation" in event.get("args", {}):
            launches[event["args"]["correlation"]] = event
        elif category == "cpu_op" and event.get("ph") == "X":
            ops[event["tid"]].append(event)
    starts = {}
    for tid, thread_ops in ops.items():
        thread_ops.sort(key=lambda e: e["ts"])
        starts[tid] = [e["ts"] for e in thread_ops]
    totals: dict[tuple[str, str, str], list[float]] = defaultdict(lambda: [0.0, 0.0])
    for event in events:
        if event.get("cat") not in DEVICE_EVENT_CATEGORIES:
            continue
        launch = launches.get(event.get("args", {}).get("correlation"))
        launcher, shapes = "?", ""
        if launch is not None:
            enclosing = _enclosing_ops(ops.get(launch["tid"], []), starts.get(launch["tid"], []), launch["ts"])
            names = [e["name"] for e in enclosing if not e["name"].startswith("##")]
            launcher = " > ".join([launch["name"], *names[-3:]])
            for op in reversed(enclosing):
                if op["name"].startswith("aten::"):
                    shapes = str(op.get("args", {}).get("Input Dims", ""))
                    break
        row = totals[(event["name"], launcher, shapes)]
        row[0] += event.get("dur", 0.0) / 1e3 / runs
        row[1] += 1 / runs
    return sorted(((ms, n, *key) for key, (ms, n) in totals.items()), key=lambda r: -r[0])


def _enclosing_ops(thread_ops: list[dict], starts: list[float], ts: float, lookback: int = 5000) -> list[dict]:
    """The operators of one thread (sorted by start) whose span holds ``ts``, outer first.
    Enclosing operators start before ``ts``; only the ``lookback`` latest starts are
    searched (an operator longer than that many later ones is missed)."""
    end = bisect.bisect_right(starts, ts)
    found = [op for op in thread_ops[max(0, end - lookback) : end] if op["ts"] + op.get("dur", 0.0) >= ts]
    return found  # sorted by start: the outermost first


def format_attribution(rows: list[tuple[float, float, str, str, str]], limit: int = 25) -> str:
    """:func:`kernel_attribution`'s rows as a plain table (at most ``limit`` rows)."""
    lines = [f"{'ms':>8} {'launches':>8}  kernel | launcher | shapes"]
    for ms, n, kernel, launcher, shapes in rows[:limit]:
        lines.append(f"{ms:8.3f} {n:8.1f}  {kernel[:90]} | {launcher[:120]} | {shapes[:160]}")
    return "\n".join(lines)


def copy_bandwidth_gbps(device: torch.device) -> float | None:
    """Measured device-to-device copy bandwidth (bytes read + written per second), in GB/s;
    ``None`` on the CPU. The ceiling that benchmarks compare memory-bound ops with."""
    if device.type != "cuda":
        return None
    n = 1 << 28  # 1 GiB of float32 read, 1 GiB written
    src = torch.empty(n, dtype=torch.float32, device=device).uniform_()
    dst = torch.empty_like(src)
    ms = median_ms(lambda k: dst.copy_(src), device, 1, 3, 20)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


def device_description(device: torch.device) -> str:
    """The GPU's name, or ``CPU (N threads)``: the first word of every benchmark header."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({torch.get_num_threads()} threads)"


def print_bench_header(device: torch.device, bandwidth: float | None, head: str, setup: str | None = None) -> None:
    """Prints a benchmark table's preamble (device, torch, pillar_ext build, the ``setup`` line
    where given, the measured copy bandwidth where there is one), then ``head`` underlined."""
    print(
        f"device: {device_description(device)}; torch {torch.__version__}; pillar_ext: {pillar_ext.compiled_ops_status()}"
    )
    if setup is not None:
        print(setup)
    if bandwidth:
        print(f"measured copy bandwidth: {bandwidth:.0f} GB/s")
    print(head)
    print("-" * len(head))


def format_optional(value: float | None, spec: str) -> str:
    """``value`` formatted with ``spec``, or ``-`` where there is none (a benchmark table cell)."""
    return format(value, spec) if value is not None else "-"


class StageTimer:
    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self._events: dict[str, list] = defaultdict(list)

    @contextlib.contextmanager
    def section(self, name: str):
        if self.device.type == "cuda":
            start = torch.cuda.Event(enable_timing=True)
            end = torch.cuda.Event(enable_timing=True)
            start.record()
            yield
            end.record()
            self._events[name].append((start, end))
        else:
            t0 = time.perf_counter()
            yield
            self._events[name].append((t0, time.perf_counter()))

    def milliseconds(self) -> dict[str, float]:
        """Total milliseconds per section name since the last :meth:`reset` (synchronises)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            return {k: sum(s.elapsed_time(e) for s, e in v) for k, v in self._events.items()}
        return {k: sum(e - s for s, e in v) * 1e3 for k, v in self._events.items()}

    def reset(self) -> None:
        self._events.clear()


class NullTimer:
    """A timer whose sections do nothing."""

    @staticmethod
    def section(name: str):
        return contextlib.nullcontext()


NULL_TIMER = NullTimer()
