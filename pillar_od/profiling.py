"""Per-stage timing for benchmarks: CUDA events on the GPU, ``perf_counter`` on the CPU.

    timer = StageTimer(device)
    with timer.section("backbone"):
        ...
    timer.milliseconds()   # {"backbone": 1.7, ...} summed over sections of the same name

The model takes an optional timer; without one each ``section`` is a no-op, so training
and ``torch.compile`` never see it.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import torch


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
