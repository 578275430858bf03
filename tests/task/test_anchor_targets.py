"""Anchor-head matching on hand-worked scenes: which anchors are positive, negative and
ignored, and what the positives regress.

Grid: 8 x 8 cells of 1 m over [-4, 4)^2 (cell centres -3.5 ... 3.5); vehicle anchors
4.5 x 2.0 m (prior) at headings 0 and 90 degrees, so that a box one metre along its length
from an anchor has BEV IoU 3.5 * 2 / (9 + 9 - 7) = 0.64, 1.5 m: 0.5, 2 m: 0.38, 1 m across
it: 0.33, and the 90-degree anchor on the box's centre 4 / 14 = 0.29.
"""

from __future__ import annotations

import math

import pytest
import torch

import pillar_ext
from pillar_od.config import ClassConfig
from pillar_od.data.frame import TYPE_PEDESTRIAN
from pillar_od.model.views import Grid
from pillar_od.task import BoxCoder, ClassTable
from pillar_od.task.anchor import ANCHOR_HEADINGS, anchor_reference, assign_anchor_targets, make_anchors, near_pairs

from .test_pillar_targets import frames_with

GRID = Grid(origin=(-4.0, -4.0), cell=(1.0, 1.0), shape=(8, 8))
VEHICLE = (ClassConfig(name="vehicle", center_z=0.5),)
A = len(ANCHOR_HEADINGS)


def anchor_index(r: int, c: int, a: int, k: int = 0, num_classes: int = 1) -> int:
    return ((r * GRID.shape[1] + c) * num_classes + k) * A + a


def assign(boxes, classes=VEHICLE, heading="sincos", **frames):
    batch = frames_with(boxes, **frames)
    table = ClassTable(classes)
    anchors = make_anchors(GRID, table.priors)
    return assign_anchor_targets(batch, anchors, table, BoxCoder(table.priors, heading)), anchors


def states(targets, frame=0):
    """``(positive, ignored)`` sets of ``(r, c, a)`` (k = 0) in ``frame``."""

    def decode(indices):
        return {(int(i) // A // GRID.shape[1], int(i) // A % GRID.shape[1], int(i) % A) for i in indices}

    positive = decode(torch.nonzero(targets.cls[frame] > 0).squeeze(1))
    ignored = decode(torch.nonzero(targets.cls_weight[frame] == 0).squeeze(1))
    return positive, ignored


def test_anchors_sit_at_the_cell_centres_with_the_prior_size_and_both_headings():
    anchors = make_anchors(GRID, ClassTable(VEHICLE).priors)
    assert anchors.shape == (8 * 8 * A, 7)
    torch.testing.assert_close(
        anchors[anchor_index(4, 2, 1)], torch.tensor([-1.5, 0.5, 0.5, 4.5, 2.0, 1.6, math.pi / 2])
    )
    torch.testing.assert_close(anchors[anchor_index(0, 7, 0)], torch.tensor([3.5, -3.5, 0.5, 4.5, 2.0, 1.6, 0.0]))


def test_a_box_exactly_on_an_anchor_is_positive_and_regresses_zero_residuals():
    t, _ = assign([[0.5, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]])
    positive, ignored = states(t)
    # Its own anchor (IoU 1) and the ones 1 m along its length (IoU 0.64).
    assert positive == {(4, 4, 0), (4, 3, 0), (4, 5, 0)}
    # 2 m along (0.38), 1 m across (0.33) and the 90-degree anchors are negatives: none ignored.
    assert ignored == set()
    exact = int(torch.nonzero(t.positive_index == anchor_index(4, 4, 0)))
    torch.testing.assert_close(t.reg[exact], torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    assert t.num_positives == 3 and t.cls.sum() == 3


def test_anchors_between_the_thresholds_are_ignored():
    # Centre between two cells: anchors 0.5 m away have IoU 0.8 (positive), 1.5 m away 0.5
    # (ignored, between 0.45 and 0.6), 2.5 m away 0.29 (negative).
    t, anchors = assign([[0.0, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]])
    iou = pillar_ext.box_iou_bev(anchors, torch.tensor([[0.0, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]]))[:, 0]
    assert iou[anchor_index(4, 2, 0)] == pytest.approx(0.5, abs=1e-5)
    positive, ignored = states(t)
    assert positive == {(4, 3, 0), (4, 4, 0)}
    assert ignored == {(4, 2, 0), (4, 5, 0)}


def test_the_best_anchor_of_a_small_box_is_positive_below_the_threshold():
    # 4.0 x 0.6 m box on anchor (4, 4, 0): IoU 2.4 / 9 = 0.27 there, 0.21 one cell along,
    # 0.12 with the 90-degree anchor: only its best anchor is positive, the rest negative.
    t, anchors = assign([[0.5, 0.5, 0.5, 4.0, 0.6, 1.6, 0.0]])
    iou = pillar_ext.box_iou_bev(anchors, torch.tensor([[0.5, 0.5, 0.5, 4.0, 0.6, 1.6, 0.0]]))[:, 0]
    assert float(iou.max()) == pytest.approx(2.4 / 9, abs=1e-5) and float(iou.max()) < 0.45
    positive, ignored = states(t)
    assert positive == {(4, 4, 0)}
    assert ignored == set()


def test_the_best_anchor_of_a_rotated_box_takes_the_90_degree_anchor():
    t, _ = assign([[0.5, 0.5, 0.5, 4.0, 0.6, 1.6, math.pi / 2 + 0.05]])
    positive, _ = states(t)
    assert positive == {(4, 4, 1)}
    # Its heading residual is relative to the anchor's 90 degrees (sincos of 0.05).
    torch.testing.assert_close(t.reg[0, 6:], torch.tensor([math.sin(0.05), math.cos(0.05)]))


def test_a_box_outside_the_grid_gives_no_positive():
    t, _ = assign([[20.0, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]])
    assert t.num_positives == 0 and bool((t.cls_weight == 1).all())


def test_a_box_without_points_is_not_learnt_and_its_overlapping_anchors_are_ignored():
    t, _ = assign([[0.0, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]], num_points=[0])
    positive, ignored = states(t)
    assert positive == set()
    assert ignored == {(4, c, 0) for c in (2, 3, 4, 5)}  # the anchors of IoU >= 0.45


def test_anchors_in_an_ignore_region_are_ignored_unless_positive():
    region = [[-3.0, -3.0, 0.5, 2.0, 2.0, 3.0, 0.0]]  # covers the centres (-3.5|-2.5, -3.5|-2.5)
    t, _ = assign([[0.5, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]], ignore={0: region})
    positive, ignored = states(t)
    assert positive == {(4, 4, 0), (4, 3, 0), (4, 5, 0)}
    assert ignored == {(r, c, a) for r in (0, 1) for c in (0, 1) for a in range(A)}


def test_frames_are_matched_against_their_own_boxes_only():
    t, _ = assign([[0.5, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]], box_batch=[1], batch_size=2)
    assert states(t, 0) == (set(), set())
    assert states(t, 1)[0] == {(4, 4, 0), (4, 3, 0), (4, 5, 0)}
    n_a = GRID.num_cells * A
    assert bool((t.positive_index // n_a == 1).all())


def test_each_class_matches_its_own_anchors_with_its_own_thresholds():
    classes = (ClassConfig(name="vehicle", center_z=0.5), ClassConfig(name="pedestrian", center_z=0.9))
    assert classes[1].anchor_iou == (0.5, 0.35)
    # A pedestrian exactly on its anchor at (0.5, 0.5): positive for class 1 only.
    t, _ = assign([[0.5, 0.5, 0.9, 0.6, 0.8, 1.8, 0.0]], classes=classes, labels=[TYPE_PEDESTRIAN])
    positive = {int(i) for i in torch.nonzero(t.cls[0] > 0).squeeze(1)}
    assert anchor_index(4, 4, 0, k=1, num_classes=2) in positive
    assert all((i // A) % 2 == 1 for i in positive)
    # A vehicle 1.5 m off its anchors' centres: IoU 0.5 is positive at pedestrian-like
    # thresholds (0.5 / 0.35) and ignored at the vehicle's defaults.
    lowered = (ClassConfig(name="vehicle", center_z=0.5, anchor_iou=(0.5, 0.35)),)
    t, _ = assign([[0.0, 0.5, 0.5, 4.5, 2.0, 1.6, 0.0]], classes=lowered)
    assert states(t)[0] == {(4, c, 0) for c in (2, 3, 4, 5)}


def test_two_boxes_sharing_a_best_anchor_give_it_to_the_one_of_higher_iou():
    small = [0.5, 0.5, 0.5, 4.0, 0.6, 1.6, 0.0]  # IoU 0.27 with (4, 4, 0)
    smaller = [0.5, 0.5, 0.5, 3.0, 0.6, 1.6, 0.0]  # IoU 0.2 there, its best too
    t, _ = assign([smaller, small])
    assert states(t)[0] == {(4, 4, 0)}
    assert torch.equal(t.boxes, torch.tensor([small]))


def test_the_near_pairs_hold_every_overlap_of_the_full_matrix():
    g = torch.Generator().manual_seed(0)
    classes = (*VEHICLE, ClassConfig(name="pedestrian", center_z=0.9))
    table = ClassTable(classes)
    anchors = make_anchors(GRID, table.priors)
    boxes = torch.cat(
        [
            torch.rand(12, 2, generator=g) * 10 - 5,
            torch.rand(12, 1, generator=g),
            torch.rand(12, 3, generator=g) * 4 + 0.3,
            torch.rand(12, 1, generator=g) * 6 - 3,
        ],
        dim=1,
    )
    box_class = torch.tensor([0, 1, -1] * 4)
    anchor, box, iou = near_pairs(anchors, boxes, box_class, len(classes))
    sparse = torch.zeros(anchors.shape[0], boxes.shape[0])
    sparse[anchor, box] = iou
    full = pillar_ext.box_iou_bev(anchors, boxes)
    anchor_class = torch.arange(anchors.shape[0]) // A % len(classes)
    full = full * (anchor_class[:, None] == box_class[None, :])  # a box matches anchors of its class only
    assert bool((full > 0).any()) and bool((box_class[box] >= 0).all())
    torch.testing.assert_close(sparse, full, atol=0, rtol=0)


# ---- the rules one frame and one class at a time (the obvious, slow form) ----


def reference_match(iou, learnable, positive_iou, negative_iou):
    """Anchors of one class in one frame against that frame's boxes of the class: ``(owner,
    weight)`` as the module docstring says, on the dense ``iou [N, M]``."""
    n, m = iou.shape
    owner = torch.full((n,), -1, dtype=torch.int64)
    best_iou = torch.zeros(n)
    for i in range(n):
        for j in range(m):
            if learnable[j] and iou[i, j] > best_iou[i]:
                best_iou[i], owner[i] = iou[i, j], j if iou[i, j] >= positive_iou else owner[i]
        if best_iou[i] < positive_iou:
            owner[i] = -1
    claims = {}  # anchor -> (iou, box), the highest-IoU claim of boxes whose best anchor it is
    for j in range(m):
        column = iou[:, j]
        if learnable[j] and column.max() > 0:
            i = int(torch.argmax(column))
            if i not in claims or column[i] > claims[i][0]:
                claims[i] = (float(column[i]), j)
    for i, (_, j) in claims.items():
        if owner[i] < 0:
            owner[i] = j
    weight = torch.ones(n)
    for i in range(n):
        unlearnt = max([float(iou[i, j]) for j in range(m) if not learnable[j]], default=0.0)
        if owner[i] < 0 and (best_iou[i] >= negative_iou or (unlearnt > 0 and unlearnt >= negative_iou)):
            weight[i] = 0.0
    return owner, weight


def reference_targets(batch, anchors, table, coder):
    k = len(table)
    n_a = anchors.shape[0]
    anchor_class = torch.arange(n_a) // A % k
    box_class = table.class_index(batch.labels)
    learnable = (box_class >= 0) & (batch.num_points >= 1)
    cls = torch.zeros(batch.batch_size, n_a)
    weight = torch.ones(batch.batch_size, n_a)
    index, owners = [], []
    for b in range(batch.batch_size):
        for c, config in enumerate(table.classes):
            mine = torch.nonzero(anchor_class == c).squeeze(1)
            in_frame = torch.nonzero((batch.box_batch == b) & (box_class == c)).squeeze(1)
            if in_frame.numel() == 0:
                continue
            iou = pillar_ext.box_iou_bev(anchors[mine], batch.boxes[in_frame])
            owner, w = reference_match(iou, learnable[in_frame], *config.anchor_iou)
            weight[b, mine] = w
            positive = torch.nonzero(owner >= 0).squeeze(1)
            cls[b, mine[positive]] = 1.0
            index.append(b * n_a + mine[positive])
            owners.append(in_frame[owner[positive]])
        regions = batch.ignore_boxes[batch.ignore_box_batch == b]
        if regions.numel():
            centres = torch.cat([anchors[:, :2], torch.zeros(n_a, 1)], dim=1)
            in_region = pillar_ext.points_in_boxes(centres, regions, bev_only=True) >= 0
            weight[b] = torch.where(in_region & (cls[b] == 0), 0.0, weight[b])
    index = torch.cat(index) if index else torch.zeros(0, dtype=torch.int64)
    owners = torch.cat(owners) if owners else torch.zeros(0, dtype=torch.int64)
    return cls, weight, index, owners


def two_class_scene(seed: int):
    """A random crowded batch (``crowded_batch``) with vehicle and pedestrian anchors:
    ``(batch, class table, anchors, box coder)``."""
    from .test_pillar_targets import crowded_batch

    table = ClassTable((*VEHICLE, ClassConfig(name="pedestrian", center_z=0.9)))
    return crowded_batch(seed), table, make_anchors(GRID, table.priors), BoxCoder(table.priors, "sincos")


@pytest.mark.parametrize("seed", range(5))
def test_the_batched_matching_equals_the_rules_one_frame_and_class_at_a_time(seed):
    """Random crowded batches of two classes: overlapping boxes, boxes sharing a best
    anchor, boxes without points, boxes off the grid, a frame without boxes, ignore regions."""
    batch, table, anchors, coder = two_class_scene(seed)
    targets = assign_anchor_targets(batch, anchors, table, coder)
    cls, weight, index, owners = reference_targets(batch, anchors, table, coder)
    assert index.numel() > 3 and bool((weight == 0).any())  # the scene has positives and ignored anchors
    assert torch.equal(targets.cls, cls)
    assert torch.equal(targets.cls_weight, weight)
    assert torch.equal(targets.positive_index, index)
    assert torch.equal(targets.boxes, batch.boxes[owners])
    expected_reg = coder.encode_rows(batch.boxes[owners], anchor_reference(anchors[index % anchors.shape[0]]))
    torch.testing.assert_close(targets.reg, expected_reg, atol=0, rtol=0)


@pytest.mark.cuda
@pytest.mark.parametrize("seed", range(3))
def test_the_cuda_matching_equals_the_cpu_one(seed):
    batch, table, anchors, coder = two_class_scene(seed)
    cpu = assign_anchor_targets(batch, anchors, table, coder)
    cuda = assign_anchor_targets(batch.to("cuda"), anchors, table, coder)
    for name in ("cls", "cls_weight", "positive_index", "boxes"):
        assert torch.equal(getattr(cuda, name).cpu(), getattr(cpu, name)), name
    torch.testing.assert_close(cuda.reg.cpu(), cpu.reg)
