"""Targets assigned and points cropped in the DataLoader's workers
(``train.targets_in_loader``, ``train.crop_in_loader``): the same targets as the step's own
assignment and the same points as the forward's own crop, carried by the batch to the
device, used by the step instead of doing it again; and the plain collate where the
workers cannot or should not."""

from __future__ import annotations

import pickle
from dataclasses import fields

import pytest
import torch

from pillar_od import training
from pillar_od.config import load_config
from pillar_od.data.build import build_dataset
from pillar_od.data.frame import collate
from pillar_od.distributed import DistInfo
from pillar_od.model import PointRange, output_grid

from .tools import FAST_RUN


def tiny_config(*overrides: str):
    return load_config(None, [*FAST_RUN, "data.num_workers=1", *overrides])


def frames(cfg, count: int = 2):
    split = build_dataset(cfg.data, "train")
    return [split[i] for i in range(count)]


def assert_same_targets(actual, expected):
    assert type(actual) is type(expected)
    for f in fields(expected):
        torch.testing.assert_close(getattr(actual, f.name), getattr(expected, f.name), rtol=0, atol=0)


@pytest.mark.parametrize("head", ["pillar", "anchor"])
def test_the_workers_targets_equal_the_steps_own(head):
    cfg = tiny_config(f"model.head.type={head}")
    collate_fn = training.training_collate(cfg)
    assert isinstance(collate_fn, training.TrainingCollate)
    batch = collate_fn(frames(cfg))
    assert batch.targets is not None and batch.targets.num_positives > 0
    # What the step assigns when the batch carries none, on the model's own output grid.
    state = training.build_state(cfg, DistInfo(), 100, None)
    assert output_grid(cfg.model) == state.model.output_grid
    expected = state.task.targets_before_forward(collate(frames(cfg)), state.model.output_grid)
    assert_same_targets(batch.targets, expected)


def test_the_collate_survives_pickling_for_spawned_workers():
    cfg = tiny_config()
    collate_fn = training.training_collate(cfg)
    collate_fn(frames(cfg))  # builds its task
    copy = pickle.loads(pickle.dumps(collate_fn))
    assert_same_targets(copy(frames(cfg)).targets, collate_fn(frames(cfg)).targets)


@pytest.mark.parametrize(
    "overrides",
    [
        ["data.num_workers=0"],  # no workers: the step assigns and crops on its device
        ["train.targets_in_loader=false", "train.crop_in_loader=false"],
        # Targets that need the forward, and no crop.
        ["model.head.type=point", "model.head.height_features=false", "train.crop_in_loader=false"],
        ["model.head.z_reference=points_top", "train.crop_in_loader=false"],
    ],
    ids=["no workers", "off", "point head", "points z reference"],
)
def test_the_plain_collate_where_the_workers_have_nothing_to_do(overrides):
    assert training.training_collate(tiny_config(*overrides)) is collate


@pytest.mark.parametrize(
    "overrides, targets, crop",
    [
        ([], True, True),
        (["train.crop_in_loader=false"], True, False),
        (["train.targets_in_loader=false"], False, True),
        (["model.head.type=point", "model.head.height_features=false"], False, True),
    ],
    ids=["both", "targets only", "crop only", "point head: crop only"],
)
def test_the_workers_do_what_is_asked_and_possible(overrides, targets, crop):
    collate_fn = training.training_collate(tiny_config(*overrides))
    assert isinstance(collate_fn, training.TrainingCollate)
    assert (collate_fn.targets, collate_fn.crop) == (targets, crop)
    batch = collate_fn(frames(tiny_config(*overrides)))
    assert (batch.targets is not None) == targets and batch.points_in_range == crop


def far_points(cfg, batch):
    """The batch with points beyond the grid and above and below every view's z range
    added (and some on the grid's edges), so that the crop has points to drop."""
    (x0, x1), (y0, y1), (z0, z1) = cfg.model.grid.x_range, cfg.model.grid.y_range, cfg.model.grid.z_range
    width = batch.points.shape[1]
    extra = torch.tensor(
        [[x1 + 5, 0, 0], [0, y0 - 1, 0], [1, 1, z1 + 3], [1, 1, z0 - 3], [x0, y0, 0], [x1, 0, 0], [0, y1, 0]]
    )
    extra = torch.cat([extra, torch.zeros(len(extra), width - 3)], dim=1)
    frames_ = [f.with_(points=torch.cat([f.points, extra])) for f in batch.frames]
    return frames_


def test_the_workers_crop_keeps_the_points_the_forward_keeps():
    """The same rows, in order, as the model's own crop; the forward given the cropped batch
    (no crop of its own) computes what the uncropped forward computes."""
    cfg = tiny_config()
    model = training.build_state(cfg, DistInfo(), 100, None).model.eval()
    plain = collate(far_points(cfg, collate(frames(cfg))))
    cropped = training.training_collate(cfg)(plain.frames)
    kept = model.in_range(plain.points)
    assert 0 < kept.sum() < len(kept) - 3, "the test needs points to drop"
    assert torch.equal(cropped.points, plain.points[kept]) and torch.equal(cropped.point_batch, plain.point_batch[kept])
    with torch.no_grad():
        want = model(plain.points, plain.point_batch, plain.batch_size)
        got = model(cropped.points, cropped.point_batch, cropped.batch_size, points_in_range=True)
    torch.testing.assert_close(got.cls_logits, want.cls_logits, rtol=0, atol=0)
    torch.testing.assert_close(got.box_regression, want.box_regression, rtol=0, atol=0)


def test_the_forward_skips_its_crop_only_when_told(monkeypatch):
    """``points_in_range=True`` reads nothing back (no nonzero); the default still crops."""
    cfg = tiny_config()
    model = training.build_state(cfg, DistInfo(), 100, None).model.eval()
    batch = training.training_collate(cfg)(frames(cfg))
    calls = []
    real = torch.nonzero
    monkeypatch.setattr(torch, "nonzero", lambda *a, **k: calls.append(1) or real(*a, **k))
    with torch.no_grad():
        model(batch.points, batch.point_batch, batch.batch_size, points_in_range=True)
        assert calls == []
        model(batch.points, batch.point_batch, batch.batch_size)
    assert calls, "the default forward crops"
    with pytest.raises(ValueError, match="exclude each other"):
        mask = torch.ones(len(batch.points), dtype=torch.bool)
        model(batch.points, batch.point_batch, batch.batch_size, point_mask=mask, points_in_range=True)


def test_the_batch_carries_its_targets_to_the_device():
    cfg = tiny_config()
    batch = training.training_collate(cfg)(frames(cfg)).to("meta")
    assert all(getattr(batch.targets, f.name).device.type == "meta" for f in fields(batch.targets))


def test_a_step_uses_the_batchs_targets_and_assigns_none(monkeypatch):
    cfg = tiny_config()
    batch = training.training_collate(cfg)(frames(cfg))
    state = training.build_state(cfg, DistInfo(), 100, None)
    state.model.train()

    def no_assignment(*args, **kwargs):
        raise AssertionError("the step assigned targets the batch carried")

    monkeypatch.setattr(state.task, "targets_before_forward", no_assignment)
    forward = state.trained.forward
    seen = []
    monkeypatch.setattr(state.trained, "forward", lambda *a, **k: seen.append(k) or forward(*a, **k))
    loss, _ = training.train_step(state, batch, cfg, torch.device("cpu"), None)
    assert seen == [{"points_in_range": True}], "the step tells the forward the batch is cropped"
    assert loss.num_positives == batch.targets.num_positives and torch.isfinite(loss.total)


def test_the_loader_of_a_run_hands_out_batches_with_targets():
    cfg = tiny_config()
    data = training.build_data(cfg, DistInfo())
    batch = next(iter(data.loader))
    assert batch.targets is not None and batch.points_in_range
    assert batch.targets.cls.shape[0] == cfg.train.batch_size


@pytest.mark.cuda
def test_cuda_crop_keeps_the_points_the_cpu_crop_keeps():
    """The workers crop on the CPU for a forward on the GPU: the predicate must not depend on
    the device, also for points on the grid's cell edges and its z bounds and one float32
    step either side of them."""
    cfg = load_config("waymo_vehicle", [])
    point_range = PointRange.of(cfg.model)
    g = torch.Generator().manual_seed(0)
    grid = cfg.model.grid
    (x0, x1), (y0, y1), (z0, z1) = grid.x_range, grid.y_range, grid.z_range
    n = 1_000_000
    lo, hi = torch.tensor([x0, y0, z0]) - 2, torch.tensor([x1, y1, z1]) + 2
    points = lo + (hi - lo) * torch.rand(n, 3, generator=g)
    # Edges: every column and row boundary of the BEV grid, and the z bounds, nudged by
    # -1, 0 and +1 float32 steps.
    xs = torch.linspace(x0, x1, grid.shape[1] + 1)
    ys = torch.linspace(y0, y1, grid.shape[0] + 1)
    edges = []
    for values, axis in ((xs, 0), (ys, 1), (torch.tensor([z0, z1]), 2)):
        for step in (-1, 0, 1):
            nudged = torch.nextafter(values, values + step) if step else values
            rows = points[: len(nudged)].clone()
            rows[:, axis] = nudged
            edges.append(rows)
    points = torch.cat([points, *edges])
    points = torch.cat([points, torch.zeros(len(points), cfg.model.point_features)], dim=1)
    on_cpu = point_range(points)
    on_gpu = point_range(points.cuda()).cpu()
    assert 0 < on_cpu.sum() < len(points)
    assert torch.equal(on_cpu, on_gpu), f"{int((on_cpu != on_gpu).sum())} points differ"
