"""Every head type on the tiny model: a few CPU training steps lower its loss, and its
output decodes into well-formed detections for every frame of the batch."""

from __future__ import annotations

import pytest
import torch

from pillar_od.config import ConfigError, load_config
from pillar_od.data.frame import TYPE_PEDESTRIAN, TYPE_VEHICLE, collate
from pillar_od.model import PillarOD
from pillar_od.task import HEAD_TYPES, build_task

from ..model.conftest import tiny_config
from ..model.scenes import make_frame

TWO_CLASSES = ["model.classes=[{name: vehicle, center_z: 0.75}, {name: pedestrian, center_z: 0.9}]"]


def check_trains_and_decodes(cfg, batch, labels: set[int]) -> None:
    """Ten Adam steps on ``batch`` lower the loss by 10%, and the model's output decodes
    into well-formed, score-sorted detections of the ``labels`` for every frame."""
    model = PillarOD(cfg.model)
    task = build_task(cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(10):
        loss = task.loss(model(batch.points, batch.point_batch, batch.batch_size), batch)
        assert loss.num_positives > 0 and torch.isfinite(loss.total)
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        losses.append(float(loss.total.detach()))
    assert losses[-1] < 0.9 * losses[0], losses

    model.eval()
    with torch.no_grad():
        detections = task.predict(model(batch.points, batch.point_batch, batch.batch_size))
    assert len(detections) == batch.batch_size
    for found in detections:
        assert 0 < len(found) <= cfg.decode.max_boxes
        assert found.boxes.shape == (len(found), 7) and torch.isfinite(found.boxes).all()
        assert bool((found.boxes[:, 3:6] > 0).all())
        assert bool((found.scores[:-1] >= found.scores[1:]).all())
        assert set(found.labels.tolist()) <= labels


@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_a_few_steps_lower_the_loss_and_the_output_decodes(head):
    torch.manual_seed(0)
    cfg = tiny_config(None, [f"model.head.type={head}", "decode.score_threshold=0.0", *TWO_CLASSES])
    batch = collate([make_frame(0, num_pedestrians=2), make_frame(1, num_pedestrians=2)])
    check_trains_and_decodes(cfg, batch, {TYPE_VEHICLE, TYPE_PEDESTRIAN})


@pytest.mark.parametrize(
    "preset, views, head, interpolation",
    [("pointpillars", [], "anchor", "bilinear"), ("mvf", ["bev", "spv"], "anchor", "nearest")],
)
def test_the_paper_baselines_train_and_decode(preset, views, head, interpolation):
    """configs/pointpillars.yaml and configs/mvf.yaml (Table 1's baselines) at test size:
    their structure is kept (views, head, projection; PointPillars' decoration without view
    CNNs), a few steps lower the loss, and the output decodes."""
    torch.manual_seed(0)
    # make_frame's sensor sits at the frame origin, 1 m above its ground.
    spherical = "model.spherical={sensor_height: 0.0, inclination_range_deg: [60, 130]}"
    cfg = tiny_config(preset, ["decode.score_threshold=0.0", spherical])
    assert list(cfg.model.views) == views
    assert cfg.model.head.type == head and cfg.model.interpolation == interpolation
    if preset == "pointpillars":
        assert list(cfg.model.decoration.views) == ["bev"]
    batch = collate([make_frame(0, num_pedestrians=0), make_frame(1, num_pedestrians=0)])
    check_trains_and_decodes(cfg, batch, {TYPE_VEHICLE})


@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_the_head_type_is_a_validated_config_key(head):
    assert load_config(None, [f"model.head.type={head}"]).model.head.type == head


def test_unknown_head_types_and_unsupported_z_references_are_refused():
    with pytest.raises(ConfigError, match="type"):
        load_config(None, ["model.head.type=anchors"])
    with pytest.raises(ConfigError, match="pillar head only"):
        load_config(None, ["model.head.type=anchor", "model.head.z_reference=points_top"])
    with pytest.raises(ConfigError, match="anchor_iou"):
        load_config(None, ["model.classes.0.anchor_iou=[0.4, 0.6]"])


def test_the_point_head_output_splits_by_frame():
    cfg = tiny_config(None, ["model.head.type=point"])
    model = PillarOD(cfg.model).eval()
    batch = collate([make_frame(0), make_frame(1)])
    with torch.no_grad():
        out = model(batch.points, batch.point_batch, 2)
    n = out.points.shape[0]
    assert out.cls_logits.shape == (n, 1) and out.box_regression.shape == (n, build_task(cfg).coder.channels)
    assert 0 < n <= batch.points.shape[0] and set(out.point_batch.tolist()) == {0, 1}
    with torch.no_grad():
        alone = model(
            batch.points[batch.point_batch == 0], torch.zeros(int((batch.point_batch == 0).sum()), dtype=torch.int64), 1
        )
    torch.testing.assert_close(out.cls_logits[out.point_batch == 0], alone.cls_logits, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize(
    "head, z_reference, early",
    [("pillar", "prior", True), ("pillar", "points_top", False), ("anchor", "prior", True), ("point", "prior", False)],
)
def test_targets_before_the_forward_are_the_targets_after_it(head, z_reference, early):
    """The training step assigns a head's targets before the forward where they do not need
    its output (``DetectionTask.targets_before_forward``); they must be the targets the loss
    assigns from the output, and the loss with them the same."""
    torch.manual_seed(0)
    cfg = tiny_config(None, [f"model.head.type={head}", f"model.head.z_reference={z_reference}", *TWO_CLASSES])
    batch = collate([make_frame(0, num_pedestrians=2), make_frame(1, num_pedestrians=2)])
    model, task = PillarOD(cfg.model), build_task(cfg)
    before = task.targets_before_forward(batch, model.output_grid)
    assert (before is not None) == early
    output = model(batch.points, batch.point_batch, batch.batch_size)
    if before is None:
        return
    after = task.targets(output, batch)
    assert before.positive_index.numel() > 0
    for name, value in vars(after).items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(getattr(before, name), value), name
    assert torch.equal(task.loss(output, batch, before).total, task.loss(output, batch).total)
