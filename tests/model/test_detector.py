"""The whole network: shapes, memory format and finiteness for every preset, gradients."""

from __future__ import annotations

import copy

import pytest
import torch

import pillar_ext
from pillar_od.config import CONFIG_DIR
from pillar_od.data.frame import collate
from pillar_od.model import PillarOD, layers
from pillar_od.model import view_net as view_net_module
from pillar_od.model.detector import union_of_intervals
from pillar_od.model.pointnet import gather_from_canvas
from pillar_od.model.view_net import set_branch_norm_cat, set_fused_residual_norm
from pillar_od.task import HEAD_TYPES, build_task
from pillar_od.task.anchor import ANCHOR_HEADINGS

from .conftest import tiny_config
from .scenes import batch_for, make_frame

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def batch_of_two(num_pedestrians=1):
    return collate([make_frame(0, num_pedestrians=num_pedestrians), make_frame(1, num_pedestrians=num_pedestrians)])


def assert_output_shapes(cfg, out):
    """The head output of a batch of two frames on the 32 x 32 tiny grid has its head
    type's shapes, is finite, and dense maps stay channels-last."""
    head, k = cfg.model.head.type, len(cfg.model.classes)
    channels = build_task(cfg).coder.channels
    if head == "point":
        n = out.points.shape[0]
        assert n > 0 and out.cls_logits.shape == (n, k) and out.box_regression.shape == (n, channels)
        assert out.point_batch.shape == (n,) and out.batch_size == 2
    else:
        # The pillar head regresses one box per cell, the anchor head one per anchor.
        anchors = k * len(ANCHOR_HEADINGS) if head == "anchor" else 1
        stride = cfg.model.output_stride
        h, w = 32 // stride, 32 // stride
        assert out.cls_logits.shape == (2, k * len(ANCHOR_HEADINGS) if head == "anchor" else k, h, w)
        assert out.box_regression.shape == (2, anchors * channels, h, w)
        assert out.grid.shape == (h, w) and out.grid.cell == (32 / w, 32 / h)
        assert out.cls_logits.is_contiguous(memory_format=torch.channels_last)
    assert torch.isfinite(out.cls_logits).all() and torch.isfinite(out.box_regression).all()


def preset_output(preset, extra=()):
    cfg = tiny_config(preset, list(extra))
    model = PillarOD(cfg.model).to(memory_format=torch.channels_last)
    batch = batch_for(cfg.model, [make_frame(0, num_pedestrians=1), make_frame(1, num_pedestrians=1)])
    return cfg, model(batch.points, batch.point_batch, batch.batch_size)


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_gives_finite_maps_of_the_right_shape(preset):
    assert_output_shapes(*preset_output(preset))


@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_every_head_type_gives_outputs_of_the_right_shape(head):
    assert_output_shapes(*preset_output("kitti_3class", [f"model.head.type={head}"]))


@pytest.mark.parametrize("views", [["bev"], ["cyv"], [], ["cyv", "bev"]])
def test_view_subsets_run(views):
    cfg = tiny_config(None, [f"model.views={views}", "model.interpolation=nearest"])
    model = PillarOD(cfg.model)
    batch = batch_of_two()
    out = model(batch.points, batch.point_batch, batch.batch_size)
    assert torch.isfinite(out.cls_logits).all()


@pytest.mark.parametrize("views", [["spv"], ["xz"], ["bev", "spv"], ["bev", "cyv", "xz"]])
def test_spherical_and_xz_views_train_a_step(views):
    """A model with the ablation views learns: one Adam step on the CPU reaches every
    parameter and lowers the loss on the same batch."""
    torch.manual_seed(0)
    # make_frame's ground is at z = -1 about 14 m around: the sensor 1 m above it.
    cfg = tiny_config(
        None,
        [
            f"model.views={views}",
            "model.spherical={sensor_height: 0.0, inclination_range_deg: [60, 130]}",
            "model.xz.z_range=[-2, 4]",
        ],
    )
    model = PillarOD(cfg.model)
    batch = batch_of_two(num_pedestrians=0)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for step in range(2):
        out = model(batch.points, batch.point_batch, batch.batch_size)
        loss = build_task(cfg).loss(out, batch).total
        assert torch.isfinite(loss)
        optimizer.zero_grad()
        loss.backward()
        if step == 0:
            missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
            assert not missing, f"no gradient reaches {missing}"
        optimizer.step()
        losses.append(loss.item())
    assert losses[1] < losses[0]


@pytest.mark.parametrize("heading", ["direct", "sincos", "axis_sincos", "release_sin"])
def test_backward_reaches_every_parameter(heading):
    cfg = tiny_config(None, [f"model.head.heading={heading}"])
    model = PillarOD(cfg.model)
    batch = batch_of_two(num_pedestrians=0)
    out = model(batch.points, batch.point_batch, batch.batch_size)
    loss = build_task(cfg).loss(out, batch)
    assert loss.num_positives > 0
    loss.total.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, f"no gradient reaches {missing}"


def test_points_outside_the_range_change_nothing():
    cfg = tiny_config()
    model = PillarOD(cfg.model).eval()
    frame = make_frame(0)
    far = torch.tensor([[100.0, 0.0, 0.0, 0.5, 0.5], [0.0, -40.0, 1.0, 0.1, 0.1], [1.0, 1.0, 9.0, 0.2, 0.2]])
    zeros = torch.zeros(frame.points.shape[0], dtype=torch.int64)
    with torch.no_grad():
        a = model(frame.points, zeros, 1)
        b = model(torch.cat([frame.points, far]), torch.zeros(frame.points.shape[0] + 3, dtype=torch.int64), 1)
    torch.testing.assert_close(a.cls_logits, b.cls_logits)
    torch.testing.assert_close(a.box_regression, b.box_regression)


def test_frames_of_a_batch_do_not_see_each_other():
    cfg = tiny_config()
    model = PillarOD(cfg.model).eval()
    f0, f1 = make_frame(0), make_frame(1)
    with torch.no_grad():
        alone = model(f0.points, torch.zeros(f0.points.shape[0], dtype=torch.int64), 1)
        batch = collate([f0, f1])
        together = model(batch.points, batch.point_batch, 2)
    torch.testing.assert_close(together.cls_logits[:1], alone.cls_logits, atol=1e-5, rtol=1e-4)


def test_wrong_point_width_is_a_clear_error():
    model = PillarOD(tiny_config().model)
    with pytest.raises(ValueError, match=r"points must be \[N, 5\]"):
        model(torch.zeros(10, 4), torch.zeros(10, dtype=torch.int64), 1)


@pytest.mark.parametrize("bad", [2, -1])
def test_point_batch_outside_the_batch_is_a_clear_error(bad):
    # A frame index >= batch_size used to run on, its points landing in no canvas (or in
    # another frame's after the pillar index wrapped).
    model = PillarOD(tiny_config().model).eval()
    batch = batch_of_two()
    point_batch = batch.point_batch.clone()
    point_batch[-1] = bad
    with pytest.raises(ValueError, match=r"point_batch values must be in \[0, batch_size=2\)"):
        model(batch.points, point_batch, 2)


def test_points_above_the_bev_range_reach_the_cylindrical_view():
    """The model keeps the union of its views' z ranges: a point above the BEV grid's z
    range but inside the cylindrical view's changes the output when that view is used, and
    changes nothing when only the BEV view is."""
    tall = ["model.grid.z_range=[-2, 4]", "model.cylindrical.z_range=[-2, 8]"]
    frame = make_frame(0)
    high = torch.tensor([[5.0, 1.0, 6.0, 0.5, 0.5]])
    for views, changes in ((["bev", "cyv"], True), (["bev"], False)):
        torch.manual_seed(0)
        model = PillarOD(tiny_config(None, tall + [f"model.views={views}"]).model).eval()
        with torch.no_grad():
            a = model(frame.points, torch.zeros(frame.points.shape[0], dtype=torch.int64), 1)
            b = model(torch.cat([frame.points, high]), torch.zeros(frame.points.shape[0] + 1, dtype=torch.int64), 1)
        assert (not torch.equal(a.cls_logits, b.cls_logits)) == changes, views


@pytest.mark.parametrize("views", [["bev", "cyv"], ["cyv", "bev"], ["bev", "xz"], ["spv"]])
def test_the_views_reusing_the_canvas_projection_project_as_they_would_alone(views):
    """The forward projects every point onto the backbone's canvas once and the BEV view
    reuses it (limited to its z range); each view's projection must equal the view's own,
    z limit included: a point above the BEV z range but inside the cylindrical one is kept
    by the crop and must still be off the BEV view's grid."""
    tall = ["model.grid.z_range=[-2, 4]", "model.cylindrical.z_range=[-2, 8]"]
    model = PillarOD(tiny_config(None, tall + [f"model.views={views}"]).model)
    xyz = make_frame(0).points[:, :3]
    xyz = torch.cat([xyz, torch.tensor([[5.0, 1.0, 6.0], [2.0, -3.0, -1.0]])])
    keep = torch.rand(xyz.shape[0], generator=torch.Generator().manual_seed(0)) < 0.7
    for mask in (None, keep):
        projections, canvas, _ = model._project(xyz, mask)
        for view, projection in zip(model.views, projections):
            alone = view.project(xyz)
            cell = alone.cell if mask is None else torch.where(mask, alone.cell, -1)
            assert torch.equal(projection.coords, alone.coords) and torch.equal(projection.cell, cell), view.name
        own = model.bev.project(xyz)
        assert torch.equal(canvas.cell, own.cell if mask is None else torch.where(mask, own.cell, -1))
    if "bev" in views:  # the point at z = 6 m: kept for the cylindrical view, off the BEV view
        assert model._project(xyz)[0][views.index("bev")].cell[-2] == -1


@pytest.mark.slow
def test_compiled_dense_networks_compute_what_the_eager_ones_do():
    """``PillarOD.compile_dense`` (``train.compile``) in float64, where rounding cannot hide
    a difference: each view CNN and the backbone give the eager outputs and gradients in
    training mode (batch statistics, the case train.compile runs), to 1e-9; a view CNN also
    through a cell weight (the fusion's first layer, as the CUDA default calls it)."""
    import copy

    cfg = tiny_config()
    torch.manual_seed(0)
    eager = PillarOD(cfg.model).double()
    compiled = copy.deepcopy(eager).compile_dense()
    nets = [(f"view_nets.{v.name}", v.grid.shape, cfg.model.view_net.embed_channels) for v in eager.views]
    nets.append(("backbone", eager.bev.grid.shape, cfg.model.fusion_channels))
    g = torch.Generator().manual_seed(1)
    for name, (h, w), channels in nets:
        cell_weights = [None]
        if name.startswith("view_nets."):
            cell_weights.append(
                torch.randn(6, eager.get_submodule(name).out_channels, generator=g, dtype=torch.float64)
            )
        for cell_weight in cell_weights:
            canvas = torch.randn(2, channels, h, w, generator=g, dtype=torch.float64)
            canvas = canvas * (torch.rand(2, 1, h, w, generator=g, dtype=torch.float64) < 0.2)  # sparse, like pillars
            results = []
            for model in (eager, compiled):
                net = model.get_submodule(name).train()
                out = net(canvas) if cell_weight is None else net(canvas, cell_weight)
                weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
                grads = torch.autograd.grad((out * weights).sum(), list(net.parameters()))
                results.append((out, grads))
            (want, want_grads), (got, got_grads) = results
            case = f"{name} (cell weight: {cell_weight is not None})"
            torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9, msg=case)
            for a, b in zip(got_grads, want_grads):
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=f"{case} gradients")


@pytest.mark.slow
def test_compiled_point_mlps_compute_what_the_eager_ones_do_at_every_point_count():
    """``PillarOD.compile_point_mlps`` (``train.compile_point_mlps``) in float64 and training
    mode (batch statistics): each per-point MLP gives the eager outputs and gradients to
    1e-9 at three point counts, the second and third through the same dynamic-shape graph;
    the parameter names stay those of the eager model."""
    import copy

    from torch._dynamo.utils import counters

    torch.manual_seed(0)
    eager = PillarOD(tiny_config().model).double().train()
    compiled = copy.deepcopy(eager).compile_point_mlps()
    graphs_before = counters["stats"]["unique_graphs"]
    assert list(compiled.state_dict()) == list(eager.state_dict())
    g = torch.Generator().manual_seed(1)
    for k, (want_mlp, got_mlp) in enumerate(zip(eager.point_mlps(), compiled.point_mlps())):
        width = want_mlp[0].in_features
        for n in (300, 517, 1201):
            x = torch.randn(n, width, generator=g, dtype=torch.float64)
            results = []
            for mlp in (want_mlp, got_mlp):
                out = mlp(x)
                weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(n), dtype=torch.float64)
                results.append((out, torch.autograd.grad((out * weights).sum(), list(mlp.parameters()))))
            (want, want_grads), (got, got_grads) = results
            torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9, msg=f"MLP {k}, {n} points")
            for a, b in zip(got_grads, want_grads):
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=f"MLP {k}, {n} points, gradients")
    # The MLPs were traced (a compile that silently ran eagerly would pass the comparisons):
    # one graph at least for each shape of MLP; MLPs of one shape may share a graph.
    shapes = {(m[0].in_features, m[0].out_features) for m in compiled.point_mlps()}
    assert counters["stats"]["unique_graphs"] - graphs_before >= len(shapes)


def test_point_mlps_are_the_models_five_per_point_mlps():
    model = PillarOD(tiny_config().model)
    mlps = model.point_mlps()
    assert len(mlps) == 3 + len(model.views)
    names = {id(m): name for name, m in model.named_modules()}
    assert [names[id(m)] for m in mlps] == [
        "pointnet",
        *(f"view_embeddings.{v.name}" for v in model.views),
        "pointwise",
        "fusion",
    ]


def test_compile_dense_compiles_static_shapes_only():
    with pytest.raises(ValueError, match="compile_dense: dynamic=True"):
        PillarOD(tiny_config().model).compile_dense(dynamic=True)


def test_union_of_intervals_merges_overlapping_and_touching_half_open_ranges():
    assert union_of_intervals([(-3, 3), (-3, 7)]) == [(-3.0, 7.0)]
    assert union_of_intervals([(2, 4), (0, 2), (5, 6)]) == [(0.0, 4.0), (5.0, 6.0)]  # [0,2) + [2,4) = [0,4)
    assert union_of_intervals([(0, 1), (1.5, 1.0), (0.2, 0.4)]) == [(0.0, 1.0)]  # empty and inner ones go
    assert union_of_intervals([]) == []


def test_the_range_keeps_points_in_either_views_z_range_and_none_between_them():
    cfg = tiny_config(None, ["model.cylindrical.z_range=[1, 2]", "model.grid.z_range=[-3, 0]"])
    model = PillarOD(cfg.model)
    assert sorted(view.z_range for view in model.views) == [(-3.0, 0.0), (1.0, 2.0)]
    z = torch.tensor([-3.0, -0.01, 0.0, 0.5, 1.0, 1.99, 2.0])
    points = torch.zeros(len(z), 3 + cfg.model.point_features)
    points[:, 0], points[:, 2] = 1.0, z
    assert model.in_range(points).tolist() == [True, True, False, False, True, True, False]


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_points_that_are_not_valid_gather_zeros_and_pass_no_gradient(mode):
    """gather_from_canvas: a valid point gets the op's sample, one that is not gets zeros and
    gives the canvas no gradient, whatever its coordinates (on the grid, on its border, NaN)."""
    g = torch.Generator().manual_seed(1)
    canvas = torch.randn(2, 5, 6, 7, generator=g, dtype=torch.float64).to(memory_format=torch.channels_last)
    coords = torch.rand(200, 2, generator=g, dtype=torch.float64) * torch.tensor([7.0, 6.0])
    coords[:5] = torch.tensor([0.0, 0.0], dtype=torch.float64)  # border: taps both in and out
    coords[5] = float("nan")
    point_batch = (torch.rand(200, generator=g) < 0.5).long()
    valid = torch.rand(200, generator=g) < 0.6
    valid[:6] = False
    leaf = canvas.clone().requires_grad_()
    out = gather_from_canvas(leaf, coords, point_batch, valid, mode)
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    out.backward(grad)
    assert torch.equal(out[~valid], torch.zeros_like(out[~valid]))
    expected = pillar_ext.bilinear_gather(canvas, coords[valid], point_batch[valid], mode=mode)
    torch.testing.assert_close(out[valid], expected, rtol=0, atol=0)
    # The gradient is that of the valid points alone.
    only_valid = canvas.clone().requires_grad_()
    pillar_ext.bilinear_gather(only_valid, coords[valid], point_batch[valid], mode=mode).backward(grad[valid])
    torch.testing.assert_close(leaf.grad, only_valid.grad, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_the_fusion_layer_before_the_gather_is_the_fusion_layer_after_it(mode):
    """``W @ gather(F) == gather(W F)``: the gather interpolates linearly, so the fusion's
    first layer may act on the canvas first (PillarOD.fuse_before_gather), forward and
    backward, for points inside, on the border and outside the grid."""
    g = torch.Generator().manual_seed(0)
    features = torch.randn(2, 24, 9, 13, generator=g, dtype=torch.float64).to(memory_format=torch.channels_last)
    weight = torch.randn(8, 24, generator=g, dtype=torch.float64)
    coords = torch.rand(300, 2, generator=g, dtype=torch.float64) * torch.tensor([15.0, 11.0]) - 1.0
    point_batch = (torch.rand(300, generator=g) < 0.5).long()
    valid = torch.rand(300, generator=g) < 0.9
    results = []
    for early in (False, True):
        f, w = features.clone().requires_grad_(), weight.clone().requires_grad_()
        if early:
            out = gather_from_canvas(
                torch.nn.functional.conv2d(f, w[:, :, None, None]), coords, point_batch, valid, mode
            )
        else:
            out = torch.nn.functional.linear(gather_from_canvas(f, coords, point_batch, valid, mode), w)
        out.backward(torch.linspace(-1, 1, out.numel(), dtype=torch.float64).view_as(out))
        results.append((out.detach(), f.grad, w.grad))
    for before, after in zip(*results):
        torch.testing.assert_close(after, before, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("views", [["bev", "cyv"], ["bev", "xz"], ["spv"], []])
@pytest.mark.parametrize("training", [False, True])
def test_the_model_fusing_before_the_gather_gives_the_same_maps(views, training):
    """The CUDA default (fuse_before_gather) and the CPU default give the same maps, in the
    cropped, the static (evaluation) and the chunked (evaluation) forward."""
    model = PillarOD(tiny_config(None, [f"model.views=[{', '.join(views)}]"]).model).train(training)
    batch = batch_of_two()
    mask = torch.rand(batch.points.shape[0], generator=torch.Generator().manual_seed(3)) < 0.9
    kinds = [{}] if training else [{}, {"point_mask": mask}, {"point_chunk": 2000}]
    for kwargs in kinds:
        outputs = []
        for early in (False, True):
            model.fuse_before_gather = early
            with torch.no_grad():
                outputs.append(model(batch.points, batch.point_batch, batch.batch_size, **kwargs))
        for name in ("cls_logits", "box_regression"):
            torch.testing.assert_close(getattr(outputs[1], name), getattr(outputs[0], name), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("early", [False, True])
def test_the_forward_under_no_grad_can_have_its_flops_counted(early):
    """FlopCounterMode (tools/bench_model.py) hooks every module call and asks each argument
    that requires a gradient for its grad function: the fusion's weight slices that the
    CUDA default (fuse_before_gather) hands the view CNNs must not claim one under no_grad."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    model = PillarOD(tiny_config().model).eval()
    model.fuse_before_gather = early
    batch = batch_of_two()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(batch.points, batch.point_batch, batch.batch_size)
    assert counter.get_total_flops() > 0


@pytest.mark.parametrize("views", [["bev", "cyv"], ["bev", "xz"], []])
def test_inference_scatters_without_argmax_and_gives_the_same_maps(views, monkeypatch):
    """Under no_grad on the CPU every canvas scatter is pillar_ext.scatter_max_values (no
    argmax kept), and the head maps are bit for bit those of scatter_max; with a gradient
    the scatters keep their argmax."""
    from pillar_od.model import pointnet

    torch.manual_seed(0)
    model = PillarOD(tiny_config(None, [f"model.views={views}"]).model).eval()
    batch = batch_of_two()
    calls = {"values": 0, "argmax": 0}
    values_op, argmax_op = pointnet.pillar_ext.scatter_max_values, pointnet.pillar_ext.scatter_max

    def count(kind, op):
        def wrapped(*args, **kwargs):
            calls[kind] += 1
            return op(*args, **kwargs)

        return wrapped

    monkeypatch.setattr(pointnet.pillar_ext, "scatter_max_values", count("values", values_op))
    monkeypatch.setattr(pointnet.pillar_ext, "scatter_max", count("argmax", argmax_op))

    def forward():
        return model(batch.points, batch.point_batch, batch.batch_size)

    with torch.no_grad():
        fast = forward()
    scatters = len(views) + 1  # each view's canvas and the BEV canvas of the fused features
    assert calls == {"values": scatters, "argmax": 0}
    monkeypatch.setattr(pointnet, "VALUES_ONLY_DEVICES", set())
    with torch.no_grad():
        kept = forward()
    assert calls == {"values": scatters, "argmax": scatters}
    for name in ("cls_logits", "box_regression"):
        assert torch.equal(getattr(fast, name), getattr(kept, name)), name
    monkeypatch.setattr(pointnet, "VALUES_ONLY_DEVICES", {"cpu"})
    # Grad mode on: TRAINING_VALUES_ONLY_DEVICES decides (the values op keeps winners for
    # its backward; scatter_max its argmax).
    forward()
    assert calls["values"] == 2 * scatters and calls["argmax"] == scatters
    monkeypatch.setattr(pointnet, "TRAINING_VALUES_ONLY_DEVICES", set())
    forward()
    assert calls["values"] == 2 * scatters and calls["argmax"] == 2 * scatters


def test_the_fused_batch_norms_train_the_whole_detector_as_the_unfused_ones():
    """Every batch norm + ReLU that CUDA training fuses (point MLPs, canvases), forced fused
    on the CPU, against the same model unfused: one training step's loss, every parameter's
    gradient and every running statistic agree, and the fused canvases were really taken
    (channels-last model, as training builds it)."""
    cfg = tiny_config()
    torch.manual_seed(4)
    fused = PillarOD(cfg.model).to(memory_format=torch.channels_last).train()
    plain = copy.deepcopy(fused)
    layers.set_fused_batch_norm(fused, True)
    layers.set_fused_batch_norm(plain, False)
    batch = batch_of_two(num_pedestrians=0)
    task = build_task(cfg)
    calls = []
    original = layers.fused_batch_norm_relu

    def counting(norm, x):
        calls.append(type(norm).__name__)
        return original(norm, x)

    layers.fused_batch_norm_relu = counting
    try:
        loss = task.loss(fused(batch.points, batch.point_batch, batch.batch_size), batch).total
    finally:
        layers.fused_batch_norm_relu = original
    assert set(calls) == {"BatchNorm1d", "BatchNorm2d"}, "the point MLPs and the canvases both fused"
    assert calls.count("BatchNorm2d") >= 10, calls  # view CNNs, backbone and heads
    loss_plain = task.loss(plain(batch.points, batch.point_batch, batch.batch_size), batch).total
    torch.testing.assert_close(loss, loss_plain, rtol=1e-4, atol=1e-5)
    loss.backward()
    loss_plain.backward()
    for (name, a), (_, b) in zip(fused.named_parameters(), plain.named_parameters()):
        scale = b.grad.abs().max().item() if b.grad is not None else 0.0
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-3 * scale + 1e-7, msg=name)
    for (name, a), (_, b) in zip(fused.named_buffers(), plain.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)


def test_branch_norm_cat_trains_the_whole_detector_as_the_branch_by_branch_path():
    """train.branch_norm_cat: the view CNNs' upsampled branches normalised by one op into
    their concatenation and multiplied by the fusion's first layer in one product, forced
    on the CPU (fused batch norms, the fusion before the gather, as CUDA training runs them),
    against the same model branch by branch: one training step's loss, every gradient and
    every running statistic agree, and the one-product path was really taken."""
    cfg = tiny_config()
    torch.manual_seed(6)
    together = PillarOD(cfg.model).to(memory_format=torch.channels_last).train()
    apart = copy.deepcopy(together)
    for model in (together, apart):
        layers.set_fused_batch_norm(model, True)
        model.fuse_before_gather = True
    set_branch_norm_cat(together, True)
    batch = batch_of_two(num_pedestrians=0)
    task = build_task(cfg)
    calls = []
    original = layers.normalised_cell_linear

    def counting(norms, parts, weight):
        calls.append(len(parts))
        return original(norms, parts, weight)

    view_net_module.normalised_cell_linear = counting
    try:
        loss = task.loss(together(batch.points, batch.point_batch, batch.batch_size), batch).total
    finally:
        view_net_module.normalised_cell_linear = original
    assert calls == [len(cfg.model.view_net.strides)] * len(together.views), calls
    loss_apart = task.loss(apart(batch.points, batch.point_batch, batch.batch_size), batch).total
    torch.testing.assert_close(loss, loss_apart, rtol=1e-5, atol=1e-6)
    loss.backward()
    loss_apart.backward()
    for (name, a), (_, b) in zip(together.named_parameters(), apart.named_parameters()):
        scale = b.grad.abs().max().item() if b.grad is not None else 0.0
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-4 * scale + 1e-7, msg=name)
    for (name, a), (_, b) in zip(together.named_buffers(), apart.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)


def test_fused_residual_norm_trains_the_whole_detector_as_the_separate_ops():
    """train.fused_residual_norm: every view CNN basic block's second batch norm, shortcut
    sum and ReLU as one op, forced on the CPU (fused batch norms, as CUDA training runs
    them), against the same model with the separate ops: one training step's loss, every
    gradient and every running statistic agree, and the op ran in every block."""
    cfg = tiny_config()
    torch.manual_seed(7)
    together = PillarOD(cfg.model).to(memory_format=torch.channels_last).train()
    apart = copy.deepcopy(together)
    for model in (together, apart):
        layers.set_fused_batch_norm(model, True)
    set_fused_residual_norm(together, True)
    batch = batch_of_two(num_pedestrians=0)
    task = build_task(cfg)
    calls = []
    original = layers.pillar_ext.batch_norm_add_relu
    layers.pillar_ext.batch_norm_add_relu = lambda *a, **k: calls.append(1) or original(*a, **k)
    try:
        loss = task.loss(together(batch.points, batch.point_batch, batch.batch_size), batch).total
    finally:
        layers.pillar_ext.batch_norm_add_relu = original
    blocks = len(cfg.model.view_net.strides) * cfg.model.view_net.blocks * len(together.views)
    assert len(calls) == blocks, (len(calls), blocks)
    loss_apart = task.loss(apart(batch.points, batch.point_batch, batch.batch_size), batch).total
    torch.testing.assert_close(loss, loss_apart, rtol=1e-5, atol=1e-6)
    loss.backward()
    loss_apart.backward()
    # The op rounds the normalised value plus the residual once, torch twice. In float32
    # those last-bit differences (1e-6 in the head outputs) flip a ReLU mask or two in the
    # regression head, at the grid's few positive cells, which moves the gradients of every
    # layer below it by 1-3%. So the gradients are held to 5% of their norm here (a lost or
    # doubled shortcut gradient is off by far more), and the op's arithmetic to 1e-10 by the
    # float64 view-CNN test (tests/model/test_layers.py).
    for (name, a), (_, b) in zip(together.named_parameters(), apart.named_parameters()):
        if b.grad is None:
            assert a.grad is None, name
            continue
        assert a.grad is not None, name
        assert (a.grad - b.grad).norm() <= 5e-2 * b.grad.norm() + 1e-7, name
    for (name, a), (_, b) in zip(together.named_buffers(), apart.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
