"""Exponential moving average of a model's weights, used for evaluation (paper and its
code: decay 0.999).

The average starts as an exact copy of the model (the released code started it from a
separate random initialisation, so early evaluations measured noise). Every floating-point
entry of the state dict (parameters and BatchNorm running statistics) is averaged; integer
buffers (``num_batches_tracked``) are copied.
"""

from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

#: Above this share of the initial weights still in the average at a run's end, training warns.
INITIAL_SHARE_WARNING = 0.05


def initial_share(decay: float, steps: int) -> float:
    """The weight the average still gives the model's initial (untrained) state after
    ``steps`` updates with ``decay``: ``decay ** steps``."""
    return decay**steps


def warn_if_too_short(decay: float, steps: int) -> None:
    """Warns when a run of ``steps`` is too short for ``decay``: its average, which is what
    evaluation and checkpoints' users see, would still hold more than
    :data:`INITIAL_SHARE_WARNING` of the random initial weights. ``ablation_tiny`` (600
    steps) evaluated at BEV AP 0.0 with 0.999 (55% left) and 25.8 with 0.99."""
    share = initial_share(decay, steps)
    if share > INITIAL_SHARE_WARNING:
        warnings.warn(
            f"train.ema_decay={decay} averages over about {1 / (1 - decay):.0f} steps, but this run trains "
            f"{steps}: at its end the evaluated average still holds {share:.0%} of the initial weights; "
            f"use a decay of at most {INITIAL_SHARE_WARNING ** (1 / steps):.4f} for a run this short",
            stacklevel=2,
        )


class ModelEMA:
    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must lie in [0, 1), got {decay}")
        self.module = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay = decay
        self._pairs_for: nn.Module | None = None  # the model that _pairs_cache was built for
        self._pairs_cache: list[tuple[tuple[nn.Module, str], tuple[nn.Module, str]]] = []

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """``ema = decay * ema + (1 - decay) * model`` for every floating-point entry, as
        one multi-tensor operation per kind (a few kernels, not one per tensor)."""
        floats, sources, counters, counts = [], [], [], []
        for (mine, mine_name), (theirs, their_name) in self._pairs(model):
            # Read through the owning modules on every step: ``Module.to`` and friends replace
            # buffer objects, so a tensor kept from an earlier step could be a stale copy.
            target, source = getattr(mine, mine_name), getattr(theirs, their_name)
            if target.dtype.is_floating_point:
                floats.append(target)
                sources.append(source if source.dtype == target.dtype else source.to(target.dtype))
            else:
                counters.append(target)
                counts.append(source)
        if floats:
            torch._foreach_lerp_(floats, sources, 1.0 - self.decay)
        if counters:
            torch._foreach_copy_(counters, counts)

    def _pairs(self, model: nn.Module) -> list[tuple[tuple[nn.Module, str], tuple[nn.Module, str]]]:
        """For each state-dict entry, the (sub-module, attribute name) holding it in the
        average and in ``model``. Built once per model object, so that a training step's
        update costs two attribute reads per entry instead of two ``state_dict()`` walks
        (each detaches all ~330 tensors of the vehicle model, host time on every step)."""
        if self._pairs_for is not model:
            keys = list(model.state_dict())
            if keys != list(self.module.state_dict()):
                raise ValueError(
                    "model: its state-dict entries differ from the average's (not the model this EMA copied?)"
                )
            self._pairs_cache = [(_owner(self.module, key), _owner(model, key)) for key in keys]
            self._pairs_for = model
        return self._pairs_cache

    def state_dict(self) -> dict:
        return self.module.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state)


def _owner(root: nn.Module, key: str) -> tuple[nn.Module, str]:
    """The sub-module of ``root`` and the attribute name behind state-dict entry ``key``."""
    prefix, _, name = key.rpartition(".")
    owner = root.get_submodule(prefix)
    if not isinstance(getattr(owner, name, None), torch.Tensor):
        raise ValueError(f"model: state-dict entry {key!r} is not a tensor attribute of its module (extra state?)")
    return owner, name
