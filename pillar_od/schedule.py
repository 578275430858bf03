"""The learning-rate schedule of the paper: linear warm-up from ``lr_start`` to ``lr_peak``,
then cosine decay to ``lr_end``, as a pure function of the step (so resuming is exact)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def learning_rate(step: int, total_steps: int, warmup_steps: int, lr_start: float, lr_peak: float, lr_end: float) -> float:
    """The learning rate used for optimisation step ``step`` (0-based) of ``total_steps``."""
    if warmup_steps > 0 and step < warmup_steps:
        return lr_start + (lr_peak - lr_start) * step / warmup_steps
    decay_steps = max(total_steps - warmup_steps, 1)
    progress = min(max(step - warmup_steps, 0) / decay_steps, 1.0)
    return lr_end + (lr_peak - lr_end) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class WarmupCosine:
    """The schedule's parameters. ``total_steps`` may be shortened during a run (to fit a
    time budget); the checkpoint records it, so a resumed run follows the same curve."""

    total_steps: int
    warmup_steps: int
    lr_start: float
    lr_peak: float
    lr_end: float

    def factor(self, step: int) -> float:
        """The learning rate of ``step`` over ``lr_peak`` (what ``LambdaLR`` multiplies)."""
        return learning_rate(step, self.total_steps, self.warmup_steps, self.lr_start, self.lr_peak, self.lr_end) / self.lr_peak

    def scheduler(self, optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LambdaLR:
        """A ``LambdaLR`` following this schedule; sets the optimizer's base lr to ``lr_peak``."""
        for group in optimizer.param_groups:
            group["lr"] = self.lr_peak
            group["initial_lr"] = self.lr_peak
        return torch.optim.lr_scheduler.LambdaLR(optimizer, self.factor)


def warmup_cosine(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int, lr_start: float, lr_peak: float, lr_end: float
) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` applying :func:`learning_rate`."""
    return WarmupCosine(total_steps, warmup_steps, lr_start, lr_peak, lr_end).scheduler(optimizer)
