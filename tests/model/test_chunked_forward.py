"""The chunked forward (``PillarOD.forward(point_chunk=...)``): the same output as one pass
over all points, for every preset, head, view set and decoration layout, and clear errors
where it cannot apply."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pillar_od.config import CONFIG_DIR
from pillar_od.inference import Detector
from pillar_od.model import PillarOD
from pillar_od.model.pointnet import CanvasMax, scatter_to_canvas
from pillar_od.model.views import Grid
from pillar_od.task import HEAD_TYPES

from .conftest import tiny_config
from .scenes import batch_for, make_frame

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
# Views the chunked path must handle: the paper's two, each alone, none, the ablation views
# (the XZ view samples its features at coordinates other than its pillars').
VIEW_SETS = [["bev"], ["cyv"], [], ["bev", "spv"], ["bev", "cyv", "xz"]]


def eval_model(cfg, seed: int = 0) -> PillarOD:
    """A model in evaluation mode whose batch norms have non-trivial running statistics
    (the default ones, mean 0 and variance 1, would hide a chunk reading the wrong rows)."""
    torch.manual_seed(seed)
    model = PillarOD(cfg.model)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0.0, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    return model.eval()


def two_frames(cfg):
    return batch_for(cfg.model, [make_frame(0, num_pedestrians=1), make_frame(1, num_pedestrians=1)])


def assert_same_output(whole, chunked, tolerance: float = 1e-5):
    """Every tensor of the head's output agrees within ``tolerance`` (absolute and relative:
    the MLPs may round differently per row count)."""
    assert type(whole) is type(chunked)
    compared = 0
    for field in dataclasses.fields(whole):
        a, b = getattr(whole, field.name), getattr(chunked, field.name)
        if isinstance(a, torch.Tensor):
            torch.testing.assert_close(b, a, rtol=tolerance, atol=tolerance, msg=lambda m, f=field.name: f"{f}: {m}")
            compared += 1
        else:
            assert a == b, field.name
    assert compared >= 2


def outputs(cfg, chunk: int, seed: int = 0):
    model = eval_model(cfg, seed)
    batch = two_frames(cfg)
    assert batch.points.shape[0] > 3 * chunk, "the test needs several chunks"
    with torch.no_grad():
        whole = model(batch.points, batch.point_batch, batch.batch_size)
        chunked = model(batch.points, batch.point_batch, batch.batch_size, point_chunk=chunk)
    return whole, chunked


@pytest.mark.parametrize("preset", PRESETS)
def test_chunks_give_the_output_of_one_pass_for_every_preset(preset):
    assert_same_output(*outputs(tiny_config(preset), chunk=700))


@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_chunks_give_the_output_of_one_pass_for_every_head(head):
    assert_same_output(*outputs(tiny_config("kitti_3class", [f"model.head.type={head}"]), chunk=700))


@pytest.mark.parametrize("views", VIEW_SETS)
@pytest.mark.parametrize("layout", ["compact", "release"])
def test_chunks_give_the_output_of_one_pass_for_every_view_set(views, layout):
    extra = [
        f"model.views={views}",
        f"model.decoration.layout={layout}",
        "model.spherical={sensor_height: 0.0, inclination_range_deg: [60, 130]}",
        "model.xz.z_range=[-2, 4]",
        "model.interpolation=nearest" if layout == "release" else "model.interpolation=bilinear",
    ]
    if layout == "release":  # the release layout has no frame for the ablation views
        extra.append("model.decoration.views=[bev, cyv]")
    assert_same_output(*outputs(tiny_config(None, extra), chunk=500))


def test_chunked_output_differs_when_the_model_does():
    # The comparison above can fail: two different models do not give the same output.
    cfg = tiny_config()
    whole, _ = outputs(cfg, chunk=700, seed=0)
    _, other = outputs(cfg, chunk=700, seed=1)
    with pytest.raises(AssertionError):
        assert_same_output(whole, other)


@pytest.mark.parametrize("layout", ["compact", "release"])
def test_decoration_from_pillar_tables_is_the_decoration_of_the_whole_cloud(layout):
    """Bit for bit: the tables hold what the op computed over all points."""
    cfg = tiny_config(None, [f"model.decoration.layout={layout}"])
    model = PillarOD(cfg.model)
    batch = two_frames(cfg)
    points, point_batch = batch.points[model.in_range(batch.points)], batch.point_batch[model.in_range(batch.points)]
    whole = model.decoration(points, point_batch, 2)
    tables = model.decoration.pillar_tables(points, point_batch, 2)
    parts = [
        model.decoration(points[s : s + 333], point_batch[s : s + 333], 2, tables=tables)
        for s in range(0, points.shape[0], 333)
    ]
    assert torch.equal(torch.cat(parts), whole)


def test_canvas_max_over_chunks_is_one_scatter_even_for_negative_features():
    """Empty pillars of one chunk must not cover a negative maximum from another; pillars
    no point reaches stay 0; skipped points (index -1) change nothing."""
    grid = Grid((0.0, 4.0), (0.0, 3.0), (3, 4))  # H = 3, W = 4
    g = torch.Generator().manual_seed(0)
    features = -torch.rand(200, 5, generator=g) - 0.1  # all negative
    pillar = torch.randint(-1, 2 * 12 - 3, (200,), generator=g)  # the last 3 pillars empty
    whole = scatter_to_canvas(features, pillar, 2, grid)
    merged = CanvasMax(2, grid)
    for s in range(0, 200, 37):
        merged.add(features[s : s + 37], pillar[s : s + 37])
    canvas = merged.canvas()
    assert torch.equal(canvas, whole)
    assert (canvas.permute(0, 2, 3, 1).reshape(24, 5)[-3:] == 0).all()
    assert (canvas.permute(0, 2, 3, 1).reshape(24, 5)[:-3] < 0).all()


def test_canvas_max_without_points_is_an_error():
    with pytest.raises(RuntimeError, match="before any add"):
        CanvasMax(1, Grid((0.0, 1.0), (0.0, 1.0), (1, 1))).canvas()


def test_chunked_forward_refuses_training_mode_and_gradients():
    cfg = tiny_config()
    model = PillarOD(cfg.model)
    batch = two_frames(cfg)
    with pytest.raises(ValueError, match=r"point_chunk: .*evaluation mode"), torch.no_grad():
        model(batch.points, batch.point_batch, 2, point_chunk=500)
    model.eval()
    with pytest.raises(ValueError, match=r"point_chunk: .*no gradients"):
        model(batch.points, batch.point_batch, 2, point_chunk=500)


@pytest.mark.parametrize("bad", [0, -5, True, 2.5])
def test_bad_point_chunk_is_a_clear_error(bad):
    cfg = tiny_config()
    model = PillarOD(cfg.model).eval()
    batch = two_frames(cfg)
    with torch.no_grad(), pytest.raises(ValueError, match="point_chunk must be a positive int or None"):
        model(batch.points, batch.point_batch, 2, point_chunk=bad)
    with pytest.raises(ValueError, match="point_chunk must be a positive int or None"):
        Detector(model, cfg, "cpu", point_chunk=bad)


def test_detector_gives_the_same_boxes_in_chunks():
    cfg = tiny_config(None, ["decode.score_threshold=0.0"])  # an untrained model: keep every box
    model = eval_model(cfg)
    points = make_frame(0, num_pedestrians=1).points.numpy()
    whole = Detector(model, cfg, "cpu", point_chunk=None).detect(points)
    chunked = Detector(model, cfg, "cpu", point_chunk=600).detect(points)
    assert len(whole[0]) > 0
    for a, b in zip(whole, chunked):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.cuda
@pytest.mark.parametrize("preset", ["synthetic_tiny", "waymo_vehicle"])
def test_chunks_give_the_output_of_one_pass_on_cuda(preset):
    cfg = tiny_config(preset)
    model = eval_model(cfg).cuda().to(memory_format=torch.channels_last)
    batch = two_frames(cfg).to("cuda")
    with torch.no_grad():
        whole = model(batch.points, batch.point_batch, 2)
        chunked = model(batch.points, batch.point_batch, 2, point_chunk=700)
    # CUDA sums the pillar statistics with atomics: the two passes agree to rounding.
    assert_same_output(whole, chunked)
