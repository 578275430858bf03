"""Focal loss, SmoothL1 and the normalisation by positives."""

from __future__ import annotations

import math

import pytest
import torch

from pillar_od.config import LossConfig
from pillar_od.losses import detection_loss, regression_differences, sigmoid_focal_loss, smooth_l1
from pillar_od.model.detector import DetectorOutput
from pillar_od.model.views import Grid
from pillar_od.targets import Targets


def test_focal_loss_matches_its_formula():
    logits = torch.tensor([-3.0, -0.5, 0.0, 2.0])
    targets = torch.tensor([0.0, 1.0, 0.0, 1.0])
    p = torch.sigmoid(logits)
    p_t = torch.where(targets == 1, p, 1 - p)
    alpha_t = torch.where(targets == 1, 0.25, 0.75)
    expected = -alpha_t * (1 - p_t) ** 2 * torch.log(p_t)
    torch.testing.assert_close(sigmoid_focal_loss(logits, targets, 0.25, 2.0), expected)


def test_smooth_l1_with_sigma_3():
    d = torch.tensor([0.05, -0.1, 0.5, -2.0])
    expected = torch.where(d.abs() < 1 / 9, 0.5 * 9 * d**2, d.abs() - 0.5 / 9)
    torch.testing.assert_close(smooth_l1(d, 3.0), expected)


def test_direct_heading_difference_is_wrapped_but_keeps_the_direction():
    pred = torch.zeros(3, 7)
    target = torch.zeros(3, 7)
    pred[:, 6] = torch.tensor([3.0, 0.1, math.pi])
    target[:, 6] = torch.tensor([-3.0, 0.1 + 2 * math.pi, 0.0])
    d = regression_differences(pred, target, "direct")[:, 6]
    assert d[0] == pytest.approx(6.0 - 2 * math.pi, abs=1e-5)  # across the +-pi seam: small
    assert d[1] == pytest.approx(0.0, abs=1e-5)  # a full turn is the same box
    assert abs(float(d[2])) == pytest.approx(math.pi, abs=1e-5)  # a flipped box is far off


def _output_and_targets(num_positive: int):
    b, h, w = 1, 4, 4
    cls_logits = torch.full((b, 1, h, w), -2.0)
    reg = torch.zeros(b, 7, h, w)
    cls = torch.zeros(b, h, w, 1)
    index = torch.arange(num_positive)
    cls.view(-1)[index] = 1.0
    targets = Targets(
        cls=cls, cls_weight=torch.ones(b, h, w), positive_index=index, positive_class=torch.zeros(num_positive, dtype=torch.int64),
        reg=torch.full((num_positive, 7), 0.5), boxes=torch.zeros(num_positive, 7),
    )
    return DetectorOutput(cls_logits, reg, Grid((0.0, 0.0), (1.0, 1.0), (h, w))), targets


def test_both_terms_are_divided_by_the_number_of_positives():
    config = LossConfig()
    out2, t2 = _output_and_targets(2)
    out4, t4 = _output_and_targets(4)
    l2 = detection_loss(out2, t2, config, "direct")
    l4 = detection_loss(out4, t4, config, "direct")
    # Regression: the same per-positive error, so the same normalised loss.
    assert l2.reg == pytest.approx(float(l4.reg)) and l2.reg == pytest.approx(7 * (0.5 - 0.5 / 9))
    # Classification: summed over all cells, then divided by the positives.
    focal = sigmoid_focal_loss(torch.tensor(-2.0), torch.tensor(1.0), 0.25, 2.0)
    background = sigmoid_focal_loss(torch.tensor(-2.0), torch.tensor(0.0), 0.25, 2.0)
    assert l2.cls == pytest.approx(float(2 * focal + 14 * background) / 2, rel=1e-5)
    assert l2.total == pytest.approx(float(l2.cls + l2.reg))


def test_ignored_cells_do_not_count_and_no_positives_does_not_divide_by_zero():
    out, t = _output_and_targets(0)
    t.cls_weight[0, 0, 0] = 0.0
    loss = detection_loss(out, t, LossConfig(), "direct")
    background = float(sigmoid_focal_loss(torch.tensor(-2.0), torch.tensor(0.0), 0.25, 2.0))
    assert loss.cls == pytest.approx(15 * background, rel=1e-5) and loss.reg == 0
