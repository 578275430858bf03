"""The learning-rate schedule of the paper: linear warm-up from ``lr_start`` to ``lr_peak``,
then cosine decay to ``lr_end``, as a pure function of the step (so resuming is exact)."""

from __future__ import annotations

import math

import torch


def learning_rate(step: int, total_steps: int, warmup_steps: int, lr_start: float, lr_peak: float, lr_end: float) -> float:
    """The learning rate used for optimisation step ``step`` (0-based) of ``total_steps``."""
    if warmup_steps > 0 and step < warmup_steps:
        return lr_start + (lr_peak - lr_start) * step / warmup_steps
    decay_steps = max(total_steps - warmup_steps, 1)
    progress = min(max(step - warmup_steps, 0) / decay_steps, 1.0)
    return lr_end + (lr_peak - lr_end) * 0.5 * (1.0 + math.cos(math.pi * progress))


def warmup_cosine(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int, lr_start: float, lr_peak: float, lr_end: float
) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` applying :func:`learning_rate`; the optimizer's lr must be ``lr_peak``."""
    for group in optimizer.param_groups:
        group["lr"] = lr_peak
        group["initial_lr"] = lr_peak

    def factor(step: int) -> float:
        return learning_rate(step, total_steps, warmup_steps, lr_start, lr_peak, lr_end) / lr_peak

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
