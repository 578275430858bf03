"""device_prefetch: batches on the device, one step ahead, in order, equal to Batch.to."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from pillar_od import training
from pillar_od.data.prefetch import device_prefetch

from ..test_loader_targets import frames, tiny_config


def _batches(count: int):
    cfg = tiny_config()
    collate_fn = training.training_collate(cfg)
    items = frames(cfg, count + 1)
    return [collate_fn(items[k : k + 2]) for k in range(count)]


def _assert_same_batch(actual, expected, device):
    assert actual.frame_ids == expected.frame_ids
    for f in fields(expected):
        value = getattr(expected, f.name)
        if isinstance(value, torch.Tensor):
            got = getattr(actual, f.name)
            assert got.device.type == device.type, f.name
            torch.testing.assert_close(got.cpu(), value, rtol=0, atol=0, msg=f.name)
    assert expected.targets is not None
    for f in fields(expected.targets):
        got = getattr(actual.targets, f.name)
        assert got.device.type == device.type, f.name
        torch.testing.assert_close(got.cpu(), getattr(expected.targets, f.name), rtol=0, atol=0, msg=f.name)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def test_prefetched_batches_equal_the_moved_ones_in_order(device):
    device = torch.device(device)
    batches = _batches(3)
    if device.type == "cuda":
        batches = [b.pin_memory() for b in batches]
    got = list(device_prefetch(iter(batches), device))
    assert len(got) == len(batches)
    for actual, expected in zip(got, batches):
        _assert_same_batch(actual, expected, device)


def test_prefetch_of_nothing_yields_nothing():
    assert list(device_prefetch(iter([]), torch.device("cpu"))) == []


@pytest.mark.cuda
def test_cuda_prefetch_is_one_batch_ahead_and_safe_to_overwrite():
    """The next batch's copy is issued before the current one is handed out, and a batch
    used on the compute stream reads its own values even when the copy stream is busy with
    the next one (the current stream waits; the memory is recorded against it)."""
    batches = [b.pin_memory() for b in _batches(4)]
    pulled = []

    def source():
        for k, b in enumerate(batches):
            pulled.append(k)
            yield b

    ahead = device_prefetch(source(), torch.device("cuda"))
    first = next(ahead)
    assert pulled == [0, 1], "batch 1's copy starts before batch 0 is used"
    sums = [first.points.sum()]
    for batch in ahead:
        torch.cuda._sleep(1_000_000)  # a long step on the compute stream
        sums.append(batch.points.sum())
    torch.cuda.synchronize()
    for total, expected in zip(sums, batches):
        torch.testing.assert_close(total.cpu(), expected.points.sum())
