"""Shared helpers of the model tests: presets shrunk to a CPU-test size."""

from __future__ import annotations

import pytest
import torch

from pillar_od.config import load_config

# Keeps every structural choice of a preset (views, strides, classes, heading, layer counts)
# and shrinks grids and widths so a forward and backward pass take well under a second.
TINY_MODEL = [
    "model.grid.x_range=[-16, 16]",
    "model.grid.y_range=[-16, 16]",
    "model.grid.z_range=[-2, 4]",
    "model.grid.shape=[32, 32]",
    "model.cylindrical.azimuth_bins=64",
    "model.cylindrical.z_bins=8",
    "model.cylindrical.z_range=[-2, 4]",
    "model.spherical.azimuth_bins=64",
    "model.spherical.inclination_bins=8",
    "model.xz.x_bins=32",
    "model.xz.z_bins=8",
    "model.pointnet_channels=8",
    "model.view_net.embed_channels=8",
    "model.view_net.channels=8",
    "model.view_net.upsample_channels=4",
    "model.pointwise_channels=8",
    "model.fusion_channels=8",
    "model.backbone.channels=[8, 8, 16]",
    "model.backbone.upsample_channels=[8, 8, 8]",
    "model.head.width=8",
]


def tiny_config(preset: str | None = None, extra: list[str] = ()):
    return load_config(preset, TINY_MODEL + list(extra))


@pytest.fixture(autouse=True)
def fresh_dynamo_caches():
    """torch.compile keeps its compiled versions of a function per process, at most
    ``torch._dynamo.config.recompile_limit`` (8), and every ``StaticFrames`` compiles the
    same ``_frame`` method: each new model structure (head, views, a folded model), batch
    size or autocast setting adds a version, and in one pytest process of the CUDA tests
    the ninth raised (FailOnRecompileLimitHit, H100 2026-12-24). Each test starts with
    empty caches, as a process of its own would."""
    torch._dynamo.reset()
    yield
