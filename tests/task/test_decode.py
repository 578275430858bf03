"""Decoding: top-k, score threshold, rotated NMS per class, the box limit."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from pillar_od.config import DecodeConfig, load_config
from pillar_od.data.frame import TYPE_PEDESTRIAN, TYPE_VEHICLE
from pillar_od.model.views import Grid
from pillar_od.task import build_task
from pillar_od.task.pillar import PillarOutput

GRID = Grid(origin=(0.0, 0.0), cell=(1.0, 1.0), shape=(16, 16))
TWO_CLASSES = ["model.classes=[{name: vehicle}, {name: pedestrian}]", "model.head.heading=sincos"]


DEFAULT_DECODE = DecodeConfig()


def task_with(decode: DecodeConfig = DEFAULT_DECODE):
    return build_task(replace(load_config(None, TWO_CLASSES), decode=decode))


def decode_output(output, decode: DecodeConfig = DEFAULT_DECODE):
    return task_with(decode).predict(output)


def maps_with(boxes: dict[tuple[int, int, int], list[float]], scores: dict[tuple[int, int, int], float]):
    """Output maps whose cells (class, row, col) score ``scores`` and regress ``boxes``."""
    h, w = GRID.shape
    coder = task_with().coder
    logits = torch.full((1, 2, h, w), -10.0)
    reg = torch.zeros(1, coder.channels, h, w)
    centers = GRID.cell_centers()
    for (k, r, c), score in scores.items():
        logits[0, k, r, c] = math.log(score / (1 - score))
    for (k, r, c), box in boxes.items():
        cell = centers[r * w + c : r * w + c + 1]
        reg[0, :, r, c] = coder.encode(torch.tensor([box]), cell, torch.tensor([k]))[0]
    return PillarOutput(logits, reg, GRID)


def test_duplicates_are_suppressed_and_classes_kept_apart():
    car = [5.0, 5.0, 0.8, 4.5, 2.0, 1.6, 0.3]
    car_shifted = [5.2, 5.0, 0.8, 4.5, 2.0, 1.6, 0.3]  # 3D IoU about 0.9 with car
    other_car = [12.0, 12.0, 0.8, 4.0, 1.8, 1.5, -1.0]
    walker = [5.0, 5.0, 0.9, 0.6, 0.8, 1.8, 0.0]  # inside the car, but another class
    # One box per cell (the regression is shared by the classes), so the walker sits in a
    # neighbouring cell.
    boxes = {(0, 5, 5): car, (0, 5, 4): car_shifted, (0, 12, 12): other_car, (1, 5, 6): walker}
    scores = {(0, 5, 5): 0.9, (0, 5, 4): 0.8, (0, 12, 12): 0.6, (1, 5, 6): 0.7}
    (result,) = decode_output(maps_with(boxes, scores))
    assert result.scores.tolist() == [pytest.approx(0.9), pytest.approx(0.7), pytest.approx(0.6)]
    assert result.labels.tolist() == [TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_VEHICLE]
    torch.testing.assert_close(result.boxes[0], torch.tensor(car), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(result.boxes[2], torch.tensor(other_car), atol=1e-4, rtol=1e-4)


def test_threshold_top_k_and_box_limit():
    boxes, scores = {}, {}
    for i in range(8):
        boxes[(0, 2 * i, 2 * i)] = [2 * i + 0.5, 2 * i + 0.5, 0.8, 1.0, 1.0, 1.0, 0.0]  # apart: no suppression
        scores[(0, 2 * i, 2 * i)] = 0.1 + 0.1 * i
    out = maps_with(boxes, scores)
    (all_of_them,) = decode_output(out, DecodeConfig(score_threshold=0.05))
    assert len(all_of_them) == 8
    (above,) = decode_output(out, DecodeConfig(score_threshold=0.45))
    assert len(above) == 4 and above.scores.min() >= 0.45
    (top,) = decode_output(out, DecodeConfig(pre_nms_top_k=3))
    assert len(top) == 3 and top.scores[0] == max(scores.values())
    (kept,) = decode_output(out, DecodeConfig(max_boxes=2))
    assert kept.scores.tolist() == sorted(kept.scores.tolist(), reverse=True) and len(kept) == 2


def test_nothing_above_the_threshold_gives_no_boxes():
    (result,) = decode_output(maps_with({}, {}))
    assert len(result) == 0 and result.boxes.shape == (0, 7)


def test_box_fusion_averages_each_cluster_by_score():
    from pillar_od.task.decode import fuse_boxes

    car = [5.0, 5.0, 0.8, 4.5, 2.0, 1.6, 0.3]
    behind = [5.4, 5.0, 1.0, 4.9, 2.0, 1.8, 0.3 - math.pi + 0.1]  # the same car, pointing back
    far = [20.0, 5.0, 0.8, 4.0, 1.8, 1.5, 0.0]
    near_far = [20.5, 5.0, 0.8, 4.0, 1.8, 1.5, 0.0]
    candidates = torch.tensor([car, behind, far, near_far])
    scores = torch.tensor([0.9, 0.3, 0.8, 0.2])
    fused = fuse_boxes(candidates, scores, torch.tensor([0, 2]), 0.5)
    expected_x = (0.9 * 5.0 + 0.3 * 5.4) / 1.2
    assert fused[0, 0].item() == pytest.approx(expected_x)
    assert fused[0, 5].item() == pytest.approx((0.9 * 1.6 + 0.3 * 1.8) / 1.2)
    # The backwards member counts with its axis (offset +0.1), the direction stays the car's.
    assert fused[0, 6].item() == pytest.approx(0.3 + 0.3 * 0.1 / 1.2)
    assert fused[1, 0].item() == pytest.approx((0.8 * 20.0 + 0.2 * 20.5) / 1.0)
    # A kept box never joins another cluster, even where it overlaps an earlier kept box.
    both_kept = fuse_boxes(candidates[:2], scores[:2], torch.tensor([0, 1]), 0.3)
    torch.testing.assert_close(both_kept, candidates[:2])


def test_box_fusion_in_decoding_moves_the_kept_box_only_when_enabled():
    car = [5.0, 5.0, 0.8, 4.5, 2.0, 1.6, 0.3]
    car_shifted = [5.2, 5.0, 0.8, 4.5, 2.0, 1.6, 0.3]
    maps = maps_with({(0, 5, 5): car, (0, 5, 4): car_shifted}, {(0, 5, 5): 0.9, (0, 5, 4): 0.6})
    (plain,) = decode_output(maps)
    (fused,) = decode_output(maps, replace(DEFAULT_DECODE, box_fusion_iou=0.5))
    assert len(plain) == len(fused) == 1 and fused.scores.tolist() == plain.scores.tolist()
    assert plain.boxes[0, 0].item() == pytest.approx(5.0, abs=1e-4)
    assert fused.boxes[0, 0].item() == pytest.approx((0.9 * 5.0 + 0.6 * 5.2) / 1.5, abs=1e-4)
    with pytest.raises(ValueError, match="box_fusion_iou must lie in"):
        load_config(None, ["decode.box_fusion_iou=0"])
