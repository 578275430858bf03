"""Overfitting one synthetic frame with each head type: the loss falls and the frame's own
AP gets close to 1.

This exercises everything between data and metric (decoration, both views, gather, targets,
losses, decoding, NMS, evaluation) on a problem the network must be able to solve.
"""

from __future__ import annotations

import pytest
import torch

from pillar_od.data.frame import TYPE_VEHICLE, collate
from pillar_od.data.synthetic import SyntheticConfig, SyntheticDataset
from pillar_od.eval.waymo import evaluate_waymo, ground_truth_from_frames, predictions_from_detections
from pillar_od.model import PillarOD
from pillar_od.task import build_task

from .conftest import tiny_config

HALF = 12.0  # metres: the crop of the frame that is learnt


def cropped_frame():
    frame = SyntheticDataset(SyntheticConfig(), "train")[3]
    inside = (frame.points[:, :2].abs() < HALF).all(dim=1)
    keep = (frame.boxes[:, :2].abs() < HALF - 1.0).all(dim=1) & (frame.labels == TYPE_VEHICLE) & (frame.num_points > 20)
    frame = frame.with_(
        points=frame.points[inside],
        boxes=frame.boxes[keep],
        labels=frame.labels[keep],
        num_points=frame.num_points[keep],
        difficulty=frame.difficulty[keep],
    )
    assert frame.boxes.shape[0] >= 2, "the test frame should hold a few vehicles"
    return frame


# head type -> (extra settings, the AP it must exceed, steps). The point head's many votes
# per box converge more slowly on the centre offsets (in metres, not over the prior's
# diagonal, they get a larger share of the gradient). At 120 steps its AP depended on the
# seed: seeds 0-7 gave 0.42-1.0, 4 or 5 of 8 above 0.75, and a change of rounding alone
# (an equal-in-float64 form of the upsampling) flipped seed 0. At 300 steps all eight gave
# 0.73 or more (seven of them above 0.75), so 0.7 holds with a margin; a head that does not
# learn stays near 0.
HEADS = {
    "pillar": ([], 0.9, 120),
    "pillar_center_region": (["loss.center_region=0.5"], 0.9, 120),
    "anchor": (["model.head.type=anchor"], 0.9, 120),
    "point": (["model.head.type=point", "model.head.position_scale=metres"], 0.7, 300),
}


@pytest.fixture
def one_thread():
    """One intra-op thread, as CPU training uses (train.cpu_threads): on a busy 2-core machine
    two threads waiting on each other made these 120 steps 10x slower (measured: 20 steps
    of the point head 3.1 s with one thread, 40 s with two, at load 7)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("head", sorted(HEADS))
def test_overfitting_one_frame_reaches_ap_close_to_one(head, one_thread):
    torch.manual_seed(0)
    settings, min_ap, steps = HEADS[head]
    cfg = tiny_config(
        None,
        [
            f"model.grid.x_range=[-{HALF}, {HALF}]",
            f"model.grid.y_range=[-{HALF}, {HALF}]",
            "model.grid.shape=[48, 48]",
            "model.grid.z_range=[-1, 4]",
            "model.cylindrical.z_range=[-1, 4]",
            "model.classes.0.center_z=0.75",
            "model.backbone.channels=[16, 16, 32]",
            "model.head.width=16",
            *settings,
        ],
    )
    frame = cropped_frame()
    batch = collate([frame])
    model = PillarOD(cfg.model)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    task = build_task(cfg)
    losses = []
    for _ in range(steps):
        output = model(batch.points, batch.point_batch, 1)
        loss = task.loss(output, batch)
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        losses.append(float(loss.total.detach()))
    assert losses[-1] < 0.1 * losses[0]

    model.eval()
    with torch.no_grad():
        (found,) = task.predict(model(batch.points, batch.point_batch, 1))
    gt = ground_truth_from_frames([frame])
    pred = predictions_from_detections([frame.frame_id], [found.boxes], [found.scores], [found.labels])
    ap = evaluate_waymo(gt, pred, "bev", breakdowns=("OBJECT_TYPE",))["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"]
    assert ap["AP"] > min_ap, ap
