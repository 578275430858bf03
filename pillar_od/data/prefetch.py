"""Batches moved to a CUDA device one step ahead, on a stream of their own.

    for batch in device_prefetch(loader, device):
        train_step(state, batch, ...)   # batch's tensors are on ``device`` already

Why: a host-to-device copy issued on the compute stream holds that stream for as long as
the copy runs. The batch-8 training step's copies (points, their frames, boxes and the
loader's targets: 13 copies) took 0.75 ms of an H100's step that way (2026-12-25,
docs/benchmarks.md). Issued on a side stream while the step before computes, they cost
the compute stream nothing but an event wait.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import fields

import torch

from .frame import Batch

__all__ = ["device_prefetch"]


def device_prefetch(batches: Iterable[Batch], device: torch.device) -> Iterator[Batch]:
    """The batches of ``batches``, in order, each with its tensors (and targets) on
    ``device``. On CUDA, batch k + 1's copy is issued on a side stream before batch k is
    handed out, and the current stream waits for it before batch k + 1 is used. Elsewhere
    each batch is moved as it comes (``Batch.to``).

    Pinned host memory (``DataLoader(pin_memory=True)``) makes the copies asynchronous;
    without it they are still correct but run synchronously with the host."""
    if device.type != "cuda":
        for batch in batches:
            yield batch.to(device)
        return
    copy_stream = torch.cuda.Stream(device)
    pending: Batch | None = None
    for batch in batches:
        with torch.cuda.stream(copy_stream):
            moved = batch.to(device, non_blocking=True)
        if pending is not None:
            yield _ready(pending, copy_stream, device)
        pending = moved
    if pending is not None:
        yield _ready(pending, copy_stream, device)


def _ready(batch: Batch, copy_stream: torch.cuda.Stream, device: torch.device) -> Batch:
    """``batch`` (copied on ``copy_stream``) made safe to use on the current stream: the
    current stream waits for the copies, and the allocator is told that the current stream
    uses the tensors, so their memory is not handed to the copy stream's next batch while
    the step still reads them."""
    current = torch.cuda.current_stream(device)
    current.wait_stream(copy_stream)
    for tensor in _tensors(batch):
        tensor.record_stream(current)
    return batch


def _tensors(batch: Batch) -> list[torch.Tensor]:
    """Every tensor of ``batch`` and of its targets."""
    found = [v for f in fields(batch) if isinstance(v := getattr(batch, f.name), torch.Tensor)]
    if batch.targets is not None:
        found += [v for f in fields(batch.targets) if isinstance(v := getattr(batch.targets, f.name), torch.Tensor)]
    return found
