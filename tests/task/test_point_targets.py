"""Point-head targets on hand-made points: which points are foreground of which box, which
are ignored, what they regress; and the head's gather on the output grid convention."""

from __future__ import annotations

import math

import pytest
import torch

from pillar_od.config import ClassConfig
from pillar_od.data.frame import TYPE_PEDESTRIAN, TYPE_VEHICLE
from pillar_od.model.views import Grid
from pillar_od.task import BoxCoder, ClassTable
from pillar_od.task.point import assign_point_targets

from ..operators import READ_BACK, OperatorLog
from .test_pillar_targets import frames_with

VEHICLE = (ClassConfig(name="vehicle", center_z=0.5),)
BOX = [0.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]  # x in (-2, 2), y in (-1, 1), z in (0.25, 1.75)


def assign(boxes, points, point_batch=None, classes=VEHICLE, heading="sincos", **frames):
    batch = frames_with(boxes, **frames)
    points = torch.tensor(points, dtype=torch.float32)
    point_batch = torch.zeros(points.shape[0], dtype=torch.int64) if point_batch is None else torch.tensor(point_batch)
    table = ClassTable(classes)
    coder = BoxCoder(table.priors, heading)
    return assign_point_targets(batch, points, point_batch, table, coder), coder, points


POINTS = [
    [0.5, 0.5, 1.0],  # inside
    [1.9, -0.9, 0.3],  # inside, near a corner
    [2.5, 0.0, 1.0],  # beyond its length
    [0.0, 0.0, 2.0],  # above its roof: BEV inside, 3D outside
    [0.0, 0.0, 0.1],  # the ground under it
]


def test_points_inside_a_box_in_3d_are_its_foreground_and_regress_it_from_their_position():
    t, coder, points = assign([BOX], POINTS)
    assert t.positive_index.tolist() == [0, 1]
    assert t.cls[:, 0].tolist() == [1, 1, 0, 0, 0]
    assert bool((t.cls_weight == 1).all())
    expected = coder.encode(torch.tensor([BOX, BOX]), points[:2, :2], torch.zeros(2, dtype=torch.int64))
    torch.testing.assert_close(t.reg, expected)
    # The centre offset is from the point: dx = (0 - 0.5) / diagonal of the prior.
    assert float(t.reg[0, 0]) == pytest.approx(-0.5 / math.hypot(4.5, 2.0), rel=1e-6)


def test_points_of_a_box_without_enough_points_and_of_ignore_regions_are_ignored():
    t, _, _ = assign([BOX], POINTS, num_points=[0])
    assert t.num_positives == 0 and t.cls_weight.tolist() == [0, 0, 1, 1, 1]
    region = [[2.5, 0.0, 1.0, 1.0, 1.0, 0.1, 0.0]]  # BEV test: the point at z 1.0 is over it
    t, _, _ = assign([BOX], POINTS, ignore={0: region})
    assert t.positive_index.tolist() == [0, 1] and t.cls_weight.tolist() == [1, 1, 0, 1, 1]


def test_overlapping_boxes_give_a_point_to_the_lowest_index_and_classes_their_own_column():
    classes = (ClassConfig(name="vehicle", center_z=0.5), ClassConfig(name="pedestrian", center_z=0.9))
    person = [0.5, 0.5, 1.0, 0.6, 0.8, 1.8, 0.0]
    t, _, _ = assign([person, BOX], POINTS, classes=classes, labels=[TYPE_PEDESTRIAN, TYPE_VEHICLE])
    assert t.positive_index.tolist() == [0, 1]
    assert t.positive_class.tolist() == [1, 0]
    assert torch.equal(t.boxes, torch.tensor([person, BOX]))
    # A class the model does not predict is background.
    t, _, _ = assign([BOX], POINTS, labels=[TYPE_PEDESTRIAN])
    assert t.num_positives == 0 and bool((t.cls_weight == 1).all())


def test_points_see_only_the_boxes_of_their_own_frame():
    t, _, _ = assign([BOX], POINTS[:2] * 2, point_batch=[0, 0, 1, 1], box_batch=[1], batch_size=2)
    assert t.positive_index.tolist() == [2, 3]


def test_no_boxes_give_no_foreground():
    t, _, _ = assign([], POINTS)
    assert t.num_positives == 0 and t.reg.shape == (0, 8) and bool((t.cls_weight == 1).all())


def test_cell_coordinates_put_a_cell_centre_at_half_cell_units():
    grid = Grid(origin=(-4.0, -2.0), cell=(2.0, 1.0), shape=(4, 4))
    xy = torch.tensor([[-3.0, -1.5], [3.0, 1.5], [-4.0, -2.0]])
    torch.testing.assert_close(grid.cell_coordinates(xy), torch.tensor([[0.5, 0.5], [3.5, 3.5], [0.0, 0.0]]))


def test_targets_of_several_frames_read_back_only_the_positive_count():
    """The frames' boxes and ignore regions are sliced by the host's counts: the only value
    read back (one ``nonzero``, a GPU sync) is the list of foreground points."""
    region = [[2.5, 0.0, 1.0, 1.0, 1.0, 0.1, 0.0]]
    batch = frames_with([BOX, BOX], box_batch=[0, 1], batch_size=2, ignore={1: region})
    points, point_batch = torch.tensor(POINTS + POINTS), torch.tensor([0] * 5 + [1] * 5)
    table = ClassTable(VEHICLE)
    with OperatorLog(READ_BACK, boolean_masks=True) as log:
        t = assign_point_targets(batch, points, point_batch, table, BoxCoder(table.priors, "sincos"))
    assert t.positive_index.tolist() == [0, 1, 5, 6] and t.cls_weight.tolist() == [1] * 7 + [0, 1, 1]
    assert log.found == ["aten.nonzero.default"]
