"""Target assignment on hand-made scenes: which cells are positive and what they regress."""

from __future__ import annotations

import math

import pytest
import torch

from pillar_od.config import ClassConfig
from pillar_od.data.frame import TYPE_PEDESTRIAN, TYPE_VEHICLE
from pillar_od.model.views import Grid
from pillar_od.targets import assign_targets, decode_boxes, encode_boxes, prior_tensors

GRID = Grid(origin=(-4.0, -4.0), cell=(1.0, 1.0), shape=(8, 8))  # cell centres at -3.5 ... 3.5
VEHICLE = (ClassConfig(name="vehicle", center_z=0.5),)
DIAGONAL = math.hypot(4.5, 2.0)


def assign(boxes, labels=None, num_points=None, box_batch=None, batch_size=1, classes=VEHICLE, heading="direct"):
    boxes = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 7)
    m = boxes.shape[0]
    labels = torch.tensor(labels if labels is not None else [TYPE_VEHICLE] * m, dtype=torch.int64)
    num_points = torch.tensor(num_points if num_points is not None else [100] * m, dtype=torch.int64)
    box_batch = torch.tensor(box_batch if box_batch is not None else [0] * m, dtype=torch.int64)
    return assign_targets(boxes, labels, num_points, box_batch, batch_size, GRID, classes, heading)


def positive_cells(targets, frame=0):
    hw = GRID.num_cells
    mine = targets.positive_index[(targets.positive_index // hw) == frame] % hw
    return sorted((int(i) // GRID.shape[1], int(i) % GRID.shape[1]) for i in mine)


def test_axis_aligned_box_marks_the_cells_whose_centres_it_contains():
    # x in (-1.3, 1.7) holds centres -0.5, 0.5, 1.5 (columns 3, 4, 5); y in (-0.7, 1.3) holds
    # -0.5, 0.5 (rows 3, 4).
    t = assign([[0.2, 0.3, 1.0, 3.0, 2.0, 1.5, 0.0]])
    assert positive_cells(t) == [(r, c) for r in (3, 4) for c in (3, 4, 5)]
    assert t.cls.sum() == 6 and t.cls[0, 3, 4, 0] == 1 and t.cls[0, 2, 4, 0] == 0
    assert (t.cls_weight == 1).all()
    # Regression of the cell at column 5 (x = 1.5), row 3 (y = -0.5).
    row = [(int(i) // 8, int(i) % 8) for i in t.positive_index].index((3, 5))
    expected = [
        (0.2 - 1.5) / DIAGONAL, (0.3 + 0.5) / DIAGONAL, (1.0 - 0.5) / 1.6,
        math.log(3.0 / 4.5), math.log(2.0 / 2.0), math.log(1.5 / 1.6), 0.0,
    ]
    torch.testing.assert_close(t.reg[row], torch.tensor(expected))


def test_rotated_box_uses_its_rotated_footprint():
    # l = 2.4 along +y (heading pi/2), w = 0.8: x in (-2.9, -2.1), y in (-3.7, -1.3), so one
    # column and three rows (unrotated it would be one row and three columns).
    t = assign([[-2.5, -2.5, 0.0, 2.4, 0.8, 1.0, math.pi / 2]])
    assert positive_cells(t) == [(0, 1), (1, 1), (2, 1)]
    assert t.reg[0, 6] == pytest.approx(math.pi / 2)


def test_the_first_containing_box_owns_shared_cells():
    first = [0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]  # cells (3, 3), (3, 4), (4, 3), (4, 4)
    second = [1.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.3]  # overlaps columns 4 (and adds 5)
    t = assign([first, second])
    owners = {(int(i) // 8, int(i) % 8): box for i, box in zip(t.positive_index, t.boxes[:, 6].tolist())}
    assert owners[(3, 4)] == 0.0 and owners[(4, 4)] == 0.0
    assert owners[(3, 5)] == pytest.approx(0.3)


def test_boxes_without_points_are_ignored_and_other_classes_are_background():
    vehicle_no_points = [0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]
    pedestrian = [-2.5, 2.5, 0.0, 1.0, 1.0, 1.8, 0.0]
    t = assign([vehicle_no_points, pedestrian], labels=[TYPE_VEHICLE, TYPE_PEDESTRIAN], num_points=[0, 50])
    assert t.num_positives == 0
    ignored = sorted(map(tuple, torch.nonzero(t.cls_weight[0] == 0).tolist()))
    assert ignored == [(3, 3), (3, 4), (4, 3), (4, 4)]
    assert t.cls_weight[0, 6, 1] == 1  # the pedestrian's cell is an ordinary negative


def test_each_frame_gets_its_own_boxes_and_class_channel():
    classes = (ClassConfig(name="vehicle"), ClassConfig(name="pedestrian"))
    t = assign(
        [[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [-2.5, 2.5, 0.0, 0.9, 0.9, 1.8, 0.0]],
        labels=[TYPE_VEHICLE, TYPE_PEDESTRIAN], box_batch=[1, 0], batch_size=2, classes=classes,
    )
    assert positive_cells(t, frame=0) == [(6, 1)] and positive_cells(t, frame=1) == [(3, 3), (3, 4), (4, 3), (4, 4)]
    assert t.cls[0, 6, 1].tolist() == [0.0, 1.0] and t.cls[1, 3, 3].tolist() == [1.0, 0.0]
    assert sorted(t.positive_class.tolist()) == [0, 0, 0, 0, 1]


def test_no_boxes_gives_no_positives():
    t = assign(torch.zeros(0, 7))
    assert t.num_positives == 0 and t.reg.shape == (0, 7) and t.cls.sum() == 0


@pytest.mark.parametrize("heading", ["direct", "sincos", "axis_sincos"])
def test_decoding_inverts_encoding(heading):
    g = torch.Generator().manual_seed(0)
    n = 50
    boxes = torch.cat([
        torch.rand(n, 3, generator=g) * 10 - 5, torch.rand(n, 3, generator=g) * 4 + 0.5,
        torch.rand(n, 1, generator=g) * 2 * math.pi - math.pi,
    ], dim=1)
    centers = boxes[:, :2] + torch.rand(n, 2, generator=g) - 0.5
    priors = prior_tensors(VEHICLE, "cpu").expand(n, 4)
    decoded = decode_boxes(encode_boxes(boxes, centers, priors, heading), centers, priors, heading)
    torch.testing.assert_close(decoded[:, :6], boxes[:, :6], atol=1e-5, rtol=1e-5)
    difference = torch.remainder(decoded[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert difference.abs().max() < 1e-4


def test_axis_sincos_recovers_the_axis_when_the_direction_is_unknown():
    """With the direction channels at zero (an undecided network) the decoded box still lies
    on the right axis, so its IoU is intact; only the direction may be flipped."""
    reg = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, math.sin(2 * 0.4), math.cos(2 * 0.4), 0.0, 0.0]])
    theta = decode_boxes(reg, torch.zeros(1, 2), prior_tensors(VEHICLE, "cpu"), "axis_sincos")[0, 6]
    assert min(abs(float(theta) - 0.4), abs(float(theta) - 0.4 + math.pi)) < 1e-5
