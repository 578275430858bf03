"""Targets assigned in the DataLoader's workers (``train.targets_in_loader``): the same
targets as the step's own assignment, carried by the batch to the device, used by the step
instead of assigning again; and the plain collate where the workers cannot or should not."""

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
from pillar_od.model import output_grid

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
    assert isinstance(collate_fn, training.CollateWithTargets)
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
        ["data.num_workers=0"],  # no workers: the step assigns them on its device
        ["train.targets_in_loader=false"],
        ["model.head.type=point", "model.head.height_features=false"],  # targets need the forward
        ["model.head.z_reference=points_top"],
    ],
    ids=["no workers", "off", "point head", "points z reference"],
)
def test_the_plain_collate_where_the_workers_do_not_assign(overrides):
    assert training.training_collate(tiny_config(*overrides)) is collate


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
    loss, _ = training.train_step(state, batch, cfg, torch.device("cpu"), None)
    assert loss.num_positives == batch.targets.num_positives and torch.isfinite(loss.total)


def test_the_loader_of_a_run_hands_out_batches_with_targets():
    cfg = tiny_config()
    data = training.build_data(cfg, DistInfo())
    batch = next(iter(data.loader))
    assert batch.targets is not None
    assert batch.targets.cls.shape[0] == cfg.train.batch_size
