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
        """``ema = decay * ema + (1 - decay) * model`` for every floating-point entry."""
        current = model.state_dict()
        for name, value in self.module.state_dict().items():
            source = current[name].detach()
            if value.dtype.is_floating_point:
                value.lerp_(source.to(value.dtype), 1.0 - self.decay)
            else:
                value.copy_(source)

    def state_dict(self) -> dict:
        return self.module.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state)
