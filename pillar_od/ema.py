"""Exponential moving average of a model's weights, used for evaluation (paper and its
code: decay 0.999).

The average starts as an exact copy of the model (the released code started it from a
separate random initialisation, so early evaluations measured noise). Every floating-point
entry of the state dict (parameters and BatchNorm running statistics) is averaged; integer
buffers (``num_batches_tracked``) are copied.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class ModelEMA:
    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must lie in [0, 1), got {decay}")
        self.module = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay = decay

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """``ema = decay * ema + (1 - decay) * model`` for every floating-point entry, as
        one multi-tensor operation per kind (a few kernels, not one per tensor)."""
        current = model.state_dict()
        floats, sources, counters, counts = [], [], [], []
        for name, value in self.module.state_dict().items():
            source = current[name].detach()
            if value.dtype.is_floating_point:
                floats.append(value)
                sources.append(source.to(value.dtype))
            else:
                counters.append(value)
                counts.append(source)
        if floats:
            torch._foreach_lerp_(floats, sources, 1.0 - self.decay)
        if counters:
            torch._foreach_copy_(counters, counts)

    def state_dict(self) -> dict:
        return self.module.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state)
