"""The detection loss (paper §3.4): focal loss on every output cell, SmoothL1 on the
regression of positive cells.

Both terms are divided by the number of positive cells in the batch (at least 1). The
released code summed them without normalisation, which ties the effective learning rate
to the number and size of objects per batch; normalising makes the loss scale independent
of the batch content and of the output resolution (the vehicle and pedestrian models have
4x different cell counts).

SmoothL1 with sigma (paper eq. 5) is ``F.smooth_l1_loss`` with ``beta = 1 / sigma^2``:
0.5 sigma^2 d^2 for |d| < 1 / sigma^2, |d| - 0.5 / sigma^2 beyond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .config import LossConfig
from .model.detector import DetectorOutput
from .targets import Targets


@dataclass
class LossTerms:
    """``total = cls_weight * cls + reg_weight * reg``; all scalar tensors."""

    total: torch.Tensor
    cls: torch.Tensor
    reg: torch.Tensor
    num_positives: int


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


def regression_differences(prediction: torch.Tensor, target: torch.Tensor, heading: str) -> torch.Tensor:
    """``[P, R]`` prediction minus target; for the ``"direct"`` heading the angle difference
    is wrapped to [-pi, pi) so that theta and theta + 2 pi are the same box, while theta
    and theta + pi (a flipped box) stay far apart."""
    difference = prediction - target
    if heading == "direct":
        wrapped = torch.remainder(difference[:, 6] + math.pi, 2 * math.pi) - math.pi
        difference = torch.cat([difference[:, :6], wrapped[:, None]], dim=1)
    return difference


def detection_loss(output: DetectorOutput, targets: Targets, config: LossConfig, heading: str) -> LossTerms:
    """The loss of a batch. Runs in float32 whatever the autocast dtype of ``output``."""
    logits = output.cls_logits.float().permute(0, 2, 3, 1)  # [B, H, W, K] (free for channels-last)
    focal = sigmoid_focal_loss(logits, targets.cls, config.focal_alpha, config.focal_gamma)
    normaliser = max(targets.num_positives, 1)
    cls = (focal * targets.cls_weight[..., None]).sum() / normaliser

    reg_map = output.box_regression.float().permute(0, 2, 3, 1)
    reg_map = reg_map.reshape(-1, reg_map.shape[-1])
    prediction = reg_map[targets.positive_index]
    difference = regression_differences(prediction, targets.reg, heading)
    reg = smooth_l1(difference, config.smooth_l1_sigma).sum() / normaliser

    total = config.cls_weight * cls + config.reg_weight * reg
    return LossTerms(total=total, cls=cls.detach(), reg=reg.detach(), num_positives=targets.num_positives)
