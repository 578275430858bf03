"""Shared test fixtures: devices, the real-data folder, deterministic seeds."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_root() -> Path:
    """``../shared/data`` beside the checkout, or ``$PILLAR_OD_SHARED_DATA``."""
    env = os.environ.get("PILLAR_OD_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """The real-data samples (KITTI frames, the Waymo-metric fixture); skips when absent."""
    root = shared_data_root()
    if not root.is_dir():
        pytest.skip(f"real-data samples not found at {root} (set PILLAR_OD_SHARED_DATA)")
    return root


CUDA = torch.cuda.is_available()
DEVICES = ["cpu"] + (["cuda"] if CUDA else [])


def pytest_collection_modifyitems(config, items):
    skip_cuda = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "cuda" in item.keywords and not CUDA:
            item.add_marker(skip_cuda)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
