"""Pillar-head target assignment on hand-made scenes: which cells are positive, which are
ignored, and what they regress."""

from __future__ import annotations

import math

import pytest
import torch

from pillar_od.config import ClassConfig
from pillar_od.data.frame import TYPE_PEDESTRIAN, TYPE_VEHICLE, Frame, collate
from pillar_od.model.views import Grid
from pillar_od.task import BoxCoder, ClassTable
from pillar_od.task.pillar import assign_cell_targets

GRID = Grid(origin=(-4.0, -4.0), cell=(1.0, 1.0), shape=(8, 8))  # cell centres at -3.5 ... 3.5
VEHICLE = (ClassConfig(name="vehicle", center_z=0.5),)
DIAGONAL = math.hypot(4.5, 2.0)


def frames_with(boxes, labels=None, num_points=None, box_batch=None, batch_size=1, ignore=None):
    """``batch_size`` frames holding ``boxes`` (frame of each: ``box_batch``); ``ignore``
    maps a frame to its ignore regions."""
    boxes = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 7)
    m = boxes.shape[0]
    labels = torch.tensor(labels if labels is not None else [TYPE_VEHICLE] * m, dtype=torch.int64)
    num_points = torch.tensor(num_points if num_points is not None else [100] * m, dtype=torch.int64)
    box_batch = torch.tensor(box_batch if box_batch is not None else [0] * m, dtype=torch.int64)
    frames = []
    for b in range(batch_size):
        mine = box_batch == b
        regions = (ignore or {}).get(b)
        frames.append(
            Frame(
                points=torch.zeros(1, 5),
                boxes=boxes[mine],
                labels=labels[mine],
                num_points=num_points[mine],
                difficulty=torch.zeros(int(mine.sum()), dtype=torch.int64),
                frame_id=str(b),
                ignore_boxes=None if regions is None else torch.tensor(regions, dtype=torch.float32).reshape(-1, 7),
            )
        )
    return collate(frames)


def assign(
    boxes,
    labels=None,
    num_points=None,
    box_batch=None,
    batch_size=1,
    classes=VEHICLE,
    heading="direct",
    ignore=None,
    grid=GRID,
    center_region=1.0,
):
    batch = frames_with(boxes, labels, num_points, box_batch, batch_size, ignore)
    table = ClassTable(classes)
    return assign_cell_targets(batch, grid, table, BoxCoder(table.priors, heading), center_region=center_region)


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
        (0.2 - 1.5) / DIAGONAL,
        (0.3 + 0.5) / DIAGONAL,
        (1.0 - 0.5) / 1.6,
        math.log(3.0 / 4.5),
        math.log(2.0 / 2.0),
        math.log(1.5 / 1.6),
        0.0,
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
        labels=[TYPE_VEHICLE, TYPE_PEDESTRIAN],
        box_batch=[1, 0],
        batch_size=2,
        classes=classes,
    )
    assert positive_cells(t, frame=0) == [(6, 1)] and positive_cells(t, frame=1) == [(3, 3), (3, 4), (4, 3), (4, 4)]
    assert t.cls[0, 6, 1].tolist() == [0.0, 1.0] and t.cls[1, 3, 3].tolist() == [1.0, 0.0]
    assert sorted(t.positive_class.tolist()) == [0, 0, 0, 0, 1]


def test_no_boxes_gives_no_positives():
    t = assign(torch.zeros(0, 7))
    assert t.num_positives == 0 and t.reg.shape == (0, 7) and t.cls.sum() == 0


def test_a_box_containing_no_cell_centre_gets_the_cell_holding_its_centre():
    # 0.6 x 0.6 m around (0.2, 0.3): no centre (at -0.5, 0.5, ...) inside; its centre lies in
    # column 4 (x in [0, 1)), row 4 (y in [0, 1)).
    small = [0.2, 0.3, 0.9, 0.6, 0.6, 1.8, 0.0]
    t = assign([small], labels=[TYPE_PEDESTRIAN], classes=(ClassConfig(name="pedestrian"),))
    assert positive_cells(t) == [(4, 4)]
    torch.testing.assert_close(t.boxes[0], torch.tensor(small))
    assert t.reg[0, 0] == pytest.approx((0.2 - 0.5) / math.hypot(0.6, 0.8))


def test_a_center_region_keeps_the_central_cells_positive_and_makes_the_ring_background():
    # x in (-3, 3), y in (-2, 2): 6 columns x 4 rows. Halved: x in (-1.5, 1.5) and y in
    # (-1, 1) hold the centres -0.5 and 0.5 only.
    car = [0.0, 0.0, 0.8, 6.0, 4.0, 1.6, 0.0]
    assert positive_cells(assign([car])) == [(r, c) for r in range(2, 6) for c in range(1, 7)]
    t = assign([car], center_region=0.5)
    assert positive_cells(t) == [(3, 3), (3, 4), (4, 3), (4, 4)]
    assert t.cls.sum() == 4 and t.cls[0, 2, 1, 0] == 0
    assert (t.cls_weight == 1).all()  # the ring is background, not ignored
    # The positives still regress the whole box.
    torch.testing.assert_close(t.boxes, torch.tensor([car] * 4))


def test_a_box_whose_center_region_holds_no_cell_centre_keeps_its_centre_cell():
    # Halved, the 2 x 2 m box is x, y in (-0.5, 0.5): no centre strictly inside. Its centre
    # (0, 0) lies in column 4 and row 4.
    t = assign([[0.0, 0.0, 0.8, 2.0, 2.0, 1.6, 0.0]], center_region=0.5)
    assert positive_cells(t) == [(4, 4)]
    assert t.cls_weight[0, 3, 3] == 1 and t.cls[0, 3, 3, 0] == 0


def test_boxes_not_learnt_stay_ignored_over_their_whole_extent_with_a_center_region():
    t = assign([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]], num_points=[0], center_region=0.5)
    assert t.num_positives == 0
    assert sorted(map(tuple, torch.nonzero(t.cls_weight[0] == 0).tolist())) == [(3, 3), (3, 4), (4, 3), (4, 4)]


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5])
def test_the_center_region_must_lie_in_0_1(value):
    from pillar_od.config import LossConfig

    with pytest.raises(ValueError, match="center_region"):
        LossConfig(center_region=value).validate()


@pytest.mark.parametrize("head", ["anchor", "point"])
def test_a_center_region_is_refused_for_heads_it_does_not_apply_to(head):
    from pillar_od.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="pillar head only"):
        load_config(None, [f"model.head.type={head}", "loss.center_region=0.5"])
    load_config(None, [f"model.head.type={head}", "loss.center_region=1.0"])


def test_the_centre_cell_fallback_never_takes_a_cell_owned_by_another_box():
    big = [0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]  # owns cells (3, 3), (3, 4), (4, 3), (4, 4)
    small = [0.2, 0.3, 0.0, 0.4, 0.4, 1.0, 0.0]  # inside big, contains no centre; its cell is big's
    outside = [9.0, 9.0, 0.0, 0.4, 0.4, 1.0, 0.0]  # centre off the grid: nothing to take
    t = assign([big, small, outside])
    assert {tuple(box.tolist()) for box in t.boxes} == {tuple(big)}
    assert t.num_positives == 4


def test_ignore_regions_are_neither_positive_nor_negative():
    car = [-2.0, -2.0, 0.8, 2.0, 2.0, 1.6, 0.0]  # cells (1, 1), (1, 2), (2, 1), (2, 2)
    dontcare = [1.0, 1.0, 0.0, 2.0, 2.0, 2.0, 0.0]  # cells (4, 4), (4, 5), (5, 4), (5, 5)
    overlapping = [-2.5, -2.0, 0.0, 1.0, 2.0, 2.0, 0.0]  # over the car's column 1: positives win
    t = assign([car], ignore={0: [dontcare, overlapping]})
    assert positive_cells(t) == [(1, 1), (1, 2), (2, 1), (2, 2)]
    ignored = sorted(map(tuple, torch.nonzero(t.cls_weight[0] == 0).tolist()))
    assert ignored == [(4, 4), (4, 5), (5, 4), (5, 5)]


def test_ignore_regions_stay_in_their_own_frame():
    region = [1.0, 1.0, 0.0, 2.0, 2.0, 2.0, 0.0]
    t = assign(torch.zeros(0, 7), batch_size=2, ignore={1: [region]})
    assert (t.cls_weight[0] == 1).all()
    assert int((t.cls_weight[1] == 0).sum()) == 4


def test_highest_returns_per_cell_and_frame():
    from pillar_od.task.pillar import highest_returns

    points = torch.tensor([[0.5, 0.5, 1.0], [0.2, 0.7, 1.8], [0.5, 0.5, 3.0], [9.0, 0.0, 5.0]])
    top = highest_returns(points, torch.tensor([0, 0, 1, 0]), 2, GRID)
    cell = 4 * 8 + 4  # (row 4, column 4) holds x, y in [0, 1)
    assert top[0, cell] == pytest.approx(1.8) and top[1, cell] == pytest.approx(3.0)
    assert torch.isinf(top).sum() == 2 * 64 - 2  # the point off the grid is nowhere


def test_height_features_hold_each_cells_extremes_and_the_neighbourhoods():
    from pillar_od.task.pillar import HEIGHT_FEATURES, height_features

    # A "roof" at 1.8 m in cell (4, 4), a hood at 1.0 m beside it in (4, 5), road at -0.2 m
    # two cells away in (4, 6); frame 1 has one point off the grid only.
    points = torch.tensor([[0.5, 0.5, 1.8], [0.5, 0.5, 1.2], [1.5, 0.5, 1.0], [2.5, 0.5, -0.2], [9.0, 0.0, 5.0]])
    maps = height_features(points, torch.tensor([0, 0, 0, 0, 1]), 2, GRID)
    assert maps.shape == (2, HEIGHT_FEATURES, 8, 8)
    occupied, top, low, roof, ground, near = maps[0]
    assert occupied.sum() == 3 and occupied[4, 4] == 1 and occupied[0, 0] == 0
    assert top[4, 4] == pytest.approx(1.8) and low[4, 4] == pytest.approx(1.2)
    assert top[0, 0] == 0 and low[0, 0] == 0  # empty cells read 0, flagged by ``occupied``
    # The roof window (3 m: 3 cells) lifts the hood cell to the roof; not the road cell.
    assert roof[4, 5] == pytest.approx(1.8) and roof[4, 6] == pytest.approx(1.0)
    # The ground window (6 m: 7 cells) reaches the road from the roof cell.
    assert ground[4, 4] == pytest.approx(-0.2) and near[4, 4] == 1
    assert near[0, 7] == 0 and ground[0, 7] == 0  # nothing within 3 cells of the corner
    assert (maps[1] == 0).all()  # the point off the grid is nowhere


def test_the_height_features_widen_the_head_input():
    from pillar_od.config import load_config
    from pillar_od.task.base import HeadInputs
    from pillar_od.task.pillar import HEIGHT_FEATURES, PillarHead

    config = load_config("synthetic_tiny", ["model.head.height_features=true"]).model
    head = PillarHead(config, 16)
    assert head.cls[0][0].in_channels == 16 + HEIGHT_FEATURES
    out = head(
        torch.randn(1, 16, 8, 8),
        HeadInputs(GRID, torch.tensor([[0.5, 0.5, 1.0]]), torch.zeros(1, dtype=torch.int64), 1),
    )
    assert out.cls_logits.shape == (1, 1, 8, 8) and torch.isfinite(out.box_regression).all()
    with pytest.raises(ValueError, match="height_features is implemented for the pillar head only"):
        load_config(None, ["model.head.type=anchor", "model.head.height_features=true"])


def test_code_weights_must_match_the_regression_width():
    from pillar_od.config import load_config
    from pillar_od.task import build_task

    with pytest.raises(ValueError, match="code_weights has 3 entries"):
        build_task(load_config(None, ["loss.code_weights=[1, 2, 3]"]))
    task = build_task(load_config(None, ["loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 2]"]))
    assert task.code_weights.cpu.tolist() == [1, 1, 3, 1, 1, 3, 1, 2]
    # Six weights are the offsets' whatever the heading form; its values weigh 1.
    for heading, values in (("sincos", 2), ("axis_sincos", 4), ("direct", 1)):
        six = build_task(load_config(None, ["loss.code_weights=[1, 1, 3, 1, 1, 3]", f"model.head.heading={heading}"]))
        assert six.code_weights.cpu.tolist() == [1, 1, 3, 1, 1, 3] + [1] * values


def per_frame_targets(batch, grid, classes, min_box_points=1):
    """The rules of the module docstring applied one frame and one box at a time (the
    slow, obvious form): ``(cls [B, HW, K], cls_weight [B, HW], positive cells, boxes)``."""
    import pillar_ext

    h, w = grid.shape
    centers = grid.cell_centers()
    centers3 = torch.cat([centers, torch.zeros(h * w, 1)], dim=1)
    box_class = classes.class_index(batch.labels)
    learnable = (box_class >= 0) & (batch.num_points >= min_box_points)
    cls = torch.zeros(batch.batch_size, h * w, len(classes))
    weight = torch.ones(batch.batch_size, h * w)
    positives, owners = [], []
    for b in range(batch.batch_size):
        mine = [i for i in range(batch.boxes.shape[0]) if batch.box_batch[i] == b and box_class[i] >= 0]
        owner = torch.full((h * w,), -1, dtype=torch.int64)
        for i in reversed(mine):  # the lowest index wins
            inside = pillar_ext.points_in_boxes(centers3, batch.boxes[i : i + 1], bev_only=True) == 0
            owner[inside] = i
        claimed = owner.clone()
        for i in reversed(mine):
            col = math.floor((float(batch.boxes[i, 0]) - grid.origin[0]) / grid.cell[0])
            row = math.floor((float(batch.boxes[i, 1]) - grid.origin[1]) / grid.cell[1])
            if learnable[i] and not (owner == i).any() and 0 <= col < w and 0 <= row < h and owner[row * w + col] < 0:
                claimed[row * w + col] = i
        for cell in range(h * w):
            i = int(claimed[cell])
            if i < 0:
                continue
            if learnable[i]:
                cls[b, cell, box_class[i]] = 1.0
                positives.append(b * h * w + cell)
                owners.append(i)
            else:
                weight[b, cell] = 0.0
        regions = batch.ignore_boxes[batch.ignore_box_batch == b]
        if regions.shape[0]:
            in_region = pillar_ext.points_in_boxes(centers3, regions, bev_only=True) >= 0
            weight[b][in_region & (cls[b].sum(1) == 0)] = 0.0
    return cls, weight, torch.tensor(positives, dtype=torch.int64), torch.tensor(owners, dtype=torch.int64)


def crowded_batch(seed: int):
    """Three frames of 24 random boxes (see the test below)."""
    g = torch.Generator().manual_seed(seed)
    batch_size, m = 3, 24
    xy = torch.rand(m, 2, generator=g) * 10 - 5
    size = torch.where(torch.rand(m, 1, generator=g) < 0.4, 0.3, 2.5) * (0.5 + torch.rand(m, 2, generator=g))
    boxes = torch.cat(
        [xy, torch.rand(m, 1, generator=g), size, torch.ones(m, 1), torch.rand(m, 1, generator=g) * 6.3], dim=1
    )
    boxes[:4, :2] = boxes[4:8, :2] + 0.05  # tiny boxes sharing a centre cell
    labels = torch.where(torch.rand(m, generator=g) < 0.8, TYPE_VEHICLE, TYPE_PEDESTRIAN)
    num_points = torch.where(torch.rand(m, generator=g) < 0.8, 50, 0)
    box_batch = torch.randint(0, batch_size, (m,), generator=g)
    ignore = {b: [[float(torch.rand(1, generator=g)) * 4 - 2, 1.0, 0.0, 3.0, 2.0, 1.0, 0.3]] for b in (0, 2)}
    batch = frames_with(boxes, labels.tolist(), num_points.tolist(), box_batch.tolist(), batch_size, ignore)
    return batch


@pytest.mark.parametrize("all_frames_at_once", [False, True], ids=["cpu_path", "gpu_path"])
@pytest.mark.parametrize("seed", range(6))
def test_the_batched_assignment_equals_the_frame_by_frame_rules(seed, all_frames_at_once, monkeypatch):
    """Random crowded batches: overlapping boxes, tiny boxes (centre-cell fallback, several
    wanting one cell), boxes off the grid, other classes, empty boxes, ignore regions. Both
    the CPU's frame-by-frame membership tests and the GPU's one test of all frames."""
    import pillar_od.task.pillar as pillar

    monkeypatch.setattr(pillar, "ALL_FRAMES_AT_ONCE_ON_CPU", all_frames_at_once)
    batch = crowded_batch(seed)
    table = ClassTable(VEHICLE)
    targets = assign_cell_targets(batch, GRID, table, BoxCoder(table.priors, "direct"))
    cls, weight, positives, owners = per_frame_targets(batch, GRID, table)
    assert targets.positive_index.numel() > 3  # the scene has positives to compare
    assert (weight == 0).any()
    assert torch.equal(targets.cls.reshape(cls.shape), cls)
    assert torch.equal(targets.cls_weight.reshape(weight.shape), weight)
    order = torch.argsort(positives)
    assert torch.equal(targets.positive_index, positives[order])
    assert torch.equal(targets.boxes, batch.boxes[owners[order]])


@pytest.mark.parametrize("seed", range(4))
def test_a_center_region_gives_the_same_targets_on_both_paths_and_fewer_positives(seed, monkeypatch):
    import pillar_od.task.pillar as pillar

    batch = crowded_batch(seed)
    table = ClassTable(VEHICLE)
    coder = BoxCoder(table.priors, "direct")
    full = assign_cell_targets(batch, GRID, table, coder)
    per_frame = assign_cell_targets(batch, GRID, table, coder, center_region=0.5)
    monkeypatch.setattr(pillar, "ALL_FRAMES_AT_ONCE_ON_CPU", True)
    at_once = assign_cell_targets(batch, GRID, table, coder, center_region=0.5)
    for name in ("cls", "cls_weight", "positive_index", "positive_class", "boxes", "reg"):
        assert torch.equal(getattr(at_once, name), getattr(per_frame, name)), name
    assert 0 < per_frame.num_positives < full.num_positives
    # Central cells are cells of the whole box (in these scenes; a small box's fallback
    # centre cell need not be).
    assert set(per_frame.positive_index.tolist()) <= set(full.positive_index.tolist())


def test_two_tiny_boxes_wanting_one_cell_give_it_to_the_first():
    boxes = [[0.5, 0.5, 0.5, 0.2, 0.2, 1.0, 0.0], [0.6, 0.6, 0.5, 0.2, 0.2, 1.0, 0.0]]
    targets = assign(boxes)
    assert targets.positive_index.tolist() == [4 * 8 + 4]
    assert torch.equal(targets.boxes, torch.tensor(boxes[:1]))


@pytest.mark.cuda
@pytest.mark.parametrize("center_region", [1.0, 0.5])
@pytest.mark.parametrize("seed", range(3))
def test_the_cuda_assignment_equals_the_cpu_one(seed, center_region):
    batch = crowded_batch(seed)
    table = ClassTable(VEHICLE)
    coder = BoxCoder(table.priors, "direct")
    cpu = assign_cell_targets(batch, GRID, table, coder, center_region=center_region)
    cuda = assign_cell_targets(batch.to("cuda"), GRID, table, coder, center_region=center_region)
    for name in ("cls", "cls_weight", "positive_index", "positive_class", "boxes"):
        assert torch.equal(getattr(cuda, name).cpu(), getattr(cpu, name)), name
    torch.testing.assert_close(cuda.reg.cpu(), cpu.reg)


def test_cached_cells_equal_fresh_ones_and_stay_ordinary_tensors_after_inference_mode():
    from pillar_od.task.pillar import cached_cell_centers, cached_lifted_cells, lifted_points

    grid = Grid(origin=(-3.0, -2.0), cell=(0.5, 0.25), shape=(6, 10))
    cached_cell_centers.cache_clear()
    cached_lifted_cells.cache_clear()
    with torch.inference_mode():  # as an evaluation's loss would make them first
        centers = cached_cell_centers(grid, torch.device("cpu"))
        cells3 = cached_lifted_cells(grid, 3, torch.device("cpu"))
    assert not centers.is_inference() and not cells3.is_inference()
    torch.testing.assert_close(centers, grid.cell_centers(), rtol=0, atol=0)
    frame = torch.arange(3).repeat_interleave(60)
    torch.testing.assert_close(cells3, lifted_points(grid.cell_centers().repeat(3, 1), frame), rtol=0, atol=0)
    assert cached_lifted_cells(grid, 3, torch.device("cpu")) is cells3  # made once
