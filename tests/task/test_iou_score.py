"""The pillar head's IoU branch (``model.head.iou_score``): its loss targets the 3D IoU of
each positive cell's decoded box, and decoding ranks by class and IoU probability together."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

import pillar_ext
from pillar_od.config import load_config
from pillar_od.data.frame import collate
from pillar_od.model import PillarOD
from pillar_od.task import build_task
from pillar_od.task.pillar import PillarOutput

from ..model.conftest import tiny_config
from ..model.scenes import make_frame
from .test_decode import GRID, maps_with, task_with


def test_the_iou_branch_is_one_more_map_and_its_loss_is_the_cross_entropy_against_the_boxes_iou():
    torch.manual_seed(0)
    cfg = tiny_config(None, ["model.head.iou_score=true", "loss.iou_weight=2.0"])
    model, task = PillarOD(cfg.model), build_task(cfg)
    batch = collate([make_frame(0), make_frame(1)])
    output = model(batch.points, batch.point_batch, batch.batch_size)
    assert output.iou_logits.shape == (2, 1, *output.cls_logits.shape[-2:])
    assert output.box_regression.shape[1] == task.coder.channels
    plain = replace(output, iou_logits=None)
    targets = task.targets(output, batch)
    terms, without = task.loss(output, batch, targets), task.loss(plain, batch, targets)
    assert without.iou is None and terms.iou is not None

    # The same term by hand: decode each positive cell's box, score it against its truth.
    hw = output.grid.shape[0] * output.grid.shape[1]
    reg = output.box_regression.permute(0, 2, 3, 1).reshape(-1, task.coder.channels)[targets.positive_index]
    centers = output.grid.cell_centers()[targets.positive_index % hw]
    boxes = task.coder.decode(reg, centers, targets.positive_class)
    quality = pillar_ext.box_iou_3d(boxes, targets.boxes, aligned=True)
    logit = output.iou_logits.permute(0, 2, 3, 1).reshape(-1)[targets.positive_index]
    expected = torch.nn.functional.binary_cross_entropy_with_logits(logit, quality, reduction="sum")
    expected = expected / targets.num_positives
    assert terms.iou.item() == pytest.approx(expected.item(), rel=1e-5)
    assert terms.total.item() == pytest.approx(without.total.item() + 2.0 * expected.item(), rel=1e-5)
    terms.total.backward()
    assert model.heads.reg.output.weight.grad.abs().sum() > 0


def test_decoding_ranks_by_class_and_iou_probability_together():
    car = [5.0, 5.0, 0.8, 4.5, 2.0, 1.6, 0.3]
    other = [12.0, 12.0, 0.8, 4.0, 1.8, 1.5, -1.0]
    maps = maps_with({(0, 5, 5): car, (0, 12, 12): other}, {(0, 5, 5): 0.9, (0, 12, 12): 0.6})
    iou = torch.full((1, 1, *GRID.shape), -10.0)
    iou[0, 0, 5, 5], iou[0, 0, 12, 12] = math.log(0.2 / 0.8), math.log(0.9 / 0.1)
    output = PillarOutput(maps.cls_logits, maps.box_regression, GRID, iou_logits=iou)
    task = task_with()
    (found,) = task.predict(output)
    # 0.6^0.5 * 0.9^0.5 = 0.735 ranks above 0.9^0.5 * 0.2^0.5 = 0.424.
    assert found.scores.tolist() == [pytest.approx(math.sqrt(0.54), rel=1e-5), pytest.approx(math.sqrt(0.18), rel=1e-5)]
    torch.testing.assert_close(found.boxes[0], torch.tensor(other), atol=1e-4, rtol=1e-4)
    (class_only,) = build_task(replace(task.config, decode=replace(task.config.decode, iou_score_weight=0.0))).predict(
        output
    )
    assert class_only.scores.tolist() == [pytest.approx(0.9, rel=1e-5), pytest.approx(0.6, rel=1e-5)]


def test_iou_score_options_are_validated():
    with pytest.raises(ValueError, match="iou_score is implemented for the pillar head only"):
        load_config(None, ["model.head.type=point", "model.head.iou_score=true"])
    with pytest.raises(ValueError, match="iou_score_weight must lie in"):
        load_config(None, ["decode.iou_score_weight=1.5"])
    with pytest.raises(ValueError, match="iou_weight must be >= 0"):
        load_config(None, ["loss.iou_weight=-1"])
