"""Loads the scripts of tools/ as modules, so tests can call their ``main(argv)``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def load_tool(name: str):
    spec = importlib.util.spec_from_file_location(f"pillar_od_tool_{name}", TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# A training run small enough for unit tests: the synthetic_tiny preset with a smaller
# sensor, a few frames, a narrow model on a 32 x 32 grid.
FAST_RUN = [
    "data.synthetic.train_frames=6",
    "data.synthetic.val_frames=2",
    "data.synthetic.sensor.azimuth_steps=256",
    "data.synthetic.sensor.num_beams=16",
    "model.grid.x_range=[-16, 16]",
    "model.grid.y_range=[-16, 16]",
    "model.grid.shape=[32, 32]",
    "model.cylindrical.azimuth_bins=64",
    "model.cylindrical.z_bins=8",
    "model.pointnet_channels=8",
    "model.view_net={embed_channels: 8, channels: 8, upsample_channels: 4}",
    "model.pointwise_channels=8",
    "model.fusion_channels=8",
    "model.backbone={layers: [1, 1, 1], channels: [8, 8, 16], upsample_channels: [8, 8, 8]}",
    "model.head={width: 8, layers: 1}",
    "train.batch_size=2",
    "train.steps=4",
    "train.warmup_steps=1",
    "train.log_every=1",
    "train.evaluate=false",
]
