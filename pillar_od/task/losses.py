"""Loss pieces shared by every head: focal loss, SmoothL1, and the positive-count normaliser.

Both loss terms of a head are divided by the number of positives in the batch, averaged
over the processes of a distributed run (:func:`positive_normaliser`). The authors' release
summed them without normalisation, which ties the effective learning rate to the number and
size of objects per batch; normalising makes the loss scale independent of the batch content
and of the output resolution (the vehicle and pedestrian models have 4x different cell
counts).

SmoothL1 with sigma (paper eq. 5) is ``F.smooth_l1_loss`` with ``beta = 1 / sigma^2``:
0.5 sigma^2 d^2 for |d| < 1 / sigma^2, |d| - 0.5 / sigma^2 beyond.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.distributed as dist
import torch.nn.functional as F

if TYPE_CHECKING:
    from ..config import Config
    from .box_coder import BoxCoder


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Element-wise focal loss (Lin et al. 2017) of ``logits`` against 0/1 ``targets``:
    ``-alpha_t (1 - p_t)^gamma log(p_t)``, computed stably from logits."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def smooth_l1(difference: torch.Tensor, sigma: float) -> torch.Tensor:
    """Element-wise SmoothL1 of ``difference`` (paper eq. 5)."""
    return F.smooth_l1_loss(difference, torch.zeros_like(difference), beta=1.0 / sigma**2, reduction="none")


def positive_normaliser(num_positives: int, device: torch.device) -> float | torch.Tensor:
    """The divisor of the loss terms: the number of positives, at least 1.

    In a distributed run it is the mean over processes of their positive counts, so that
    after DDP averages the gradients, the batch is normalised by its global count (sum of
    the per-process sums over the sum of the counts) whatever the split of objects between
    processes. One process: the plain count, as a Python number (no device round trip).
    """
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return float(max(num_positives, 1))
    count = torch.tensor(float(num_positives), device=device)
    dist.all_reduce(count)
    return (count / dist.get_world_size()).clamp(min=1.0)


def regression_sum(
    coder: BoxCoder, prediction: torch.Tensor, target: torch.Tensor, sigma: float, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """The summed SmoothL1 of ``coder.difference(prediction, target)`` (both ``[P, R]``),
    each value times its ``weights [R]`` (``loss.code_weights``) when given."""
    per_value = smooth_l1(coder.difference(prediction, target), sigma)
    if weights is not None:
        per_value = per_value * weights.to(per_value.device)  # a no-op for weights already there
    return per_value.sum()


def code_weights(config: Config, coder: BoxCoder) -> torch.Tensor | None:
    """``[R]`` float32 ``config.loss.code_weights`` for ``coder``'s values, None when unset.

    The weights name either the six offsets ``(dx, dy, dz, dl, dw, dh)``, the heading form's
    values then weighted 1 (so one preset serves every heading form), or every one of the
    coder's values. Raises naming the key for any other number of entries."""
    weights = list(config.loss.code_weights)
    if not weights:
        return None
    if len(weights) == 6:
        weights += [1.0] * (coder.channels - 6)
    if len(weights) != coder.channels:
        raise ValueError(
            f"loss.code_weights has {len(weights)} entries, expected 6 (dx, dy, dz, dl, dw, dh) or the "
            f"{coder.channels} values the {config.model.head.heading} head regresses (those and the heading's)"
        )
    return torch.tensor(weights, dtype=torch.float32)
