"""The static-shape frame path: ``PillarOD.forward(point_mask=...)``, the padded decoding
(``DetectionTask.predict_padded``) and ``Detector(capacity=..., cuda_graph=...)`` give the
detections of the default path, for every head, view set and decoding option; the CUDA
graph replays them."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from pillar_od.inference import Detector, check_compile_options, unmasked_concat_options
from pillar_od.task import HEAD_TYPES, build_task
from pillar_od.task.decode import PaddedDetections, nms_per_class, padded_nms_per_class

from ..operators import FROM_HOST, READ_BACK, OperatorLog
from ..ops.geometry_oracle import clustered_detections
from .conftest import tiny_config
from .scenes import make_frame
from .test_chunked_forward import assert_same_output, eval_model, two_frames

# Keep every candidate (an untrained model scores low) and few of them (fast NMS).
DECODE = ["decode.score_threshold=0.0", "decode.pre_nms_top_k=400"]
PADDING = 257


def distinct_scores(model):
    """An untrained head gives thousands of equal scores (its prior bias dominates); top-k
    then picks among ties by position, which differs with padding. Perturbed prediction
    layers give every candidate its own score."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in model.heads.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return model


def padded_batch(batch, extra_rows: int, seed: int = 0):
    """The batch's points (out-of-range ones included), then ``extra_rows`` rows of
    padding, shuffled in: a mask says which rows are points."""
    g = torch.Generator().manual_seed(seed)
    n = batch.points.shape[0]
    noise = torch.randn((extra_rows, batch.points.shape[1]), generator=g) * 5.0  # in range, mostly
    points = torch.cat([batch.points, noise])
    point_batch = torch.cat([batch.point_batch, torch.randint(0, batch.batch_size, (extra_rows,), generator=g)])
    mask = torch.arange(n + extra_rows) < n
    order = torch.randperm(n + extra_rows, generator=g)
    return points[order], point_batch[order], mask[order]


def detections_both_ways(cfg, fusion: bool = False):
    model = distinct_scores(eval_model(cfg))
    task = build_task(cfg)
    batch = two_frames(cfg)
    points, point_batch, mask = padded_batch(batch, PADDING)
    with torch.no_grad():
        default = task.predict(model(batch.points, batch.point_batch, batch.batch_size))
        padded = task.predict_padded(model(points, point_batch, batch.batch_size, point_mask=mask))
    return default, padded


def assert_same_boxes(want, got, atol: float = 1e-4, score_atol: float = 1e-5):
    """The same detections, one to one: equal labels, boxes within ``atol`` (metres,
    radians) plus 1e-5 relative and scores within ``score_atol``. Padding rows change how the MLPs' matrix kernels block
    the rows, so scores may differ in the last bits, and two boxes whose scores differ by
    less than that may swap places; anything else fails."""
    assert len(got) == len(want) > 0
    free = torch.ones(len(got), dtype=torch.bool)
    for i in range(len(want)):
        near = (
            free
            & (got.labels == want.labels[i])
            & ((got.scores - want.scores[i]).abs() <= score_atol)
            & ((got.boxes - want.boxes[i]).abs() <= atol + 1e-5 * want.boxes[i].abs()).all(dim=1)
        )
        assert near.any(), f"detection {i} of {len(want)} ({want.boxes[i].tolist()}, {want.scores[i]:.6f}) is missing"
        free[torch.nonzero(near)[0, 0]] = False
    torch.testing.assert_close(got.scores, want.scores, rtol=0.0, atol=score_atol)  # best first, both


def assert_same_detections(default, padded):
    frames = padded.frames()
    assert len(frames) == len(default)
    for want, got in zip(default, frames):
        assert_same_boxes(want, got)


@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
@pytest.mark.parametrize("fusion", [None, 0.5])
def test_padded_path_gives_the_default_detections_for_every_head(head, fusion):
    extra = [f"model.head.type={head}", *DECODE, f"decode.box_fusion_iou={'null' if fusion is None else fusion}"]
    assert_same_detections(*detections_both_ways(tiny_config("kitti_3class", extra)))


@pytest.mark.parametrize("views", [["bev"], ["cyv"], [], ["bev", "spv"], ["bev", "cyv", "xz"]])
def test_padded_path_gives_the_default_detections_for_every_view_set(views):
    extra = [
        f"model.views={views}",
        "model.spherical={sensor_height: 0.0, inclination_range_deg: [60, 130]}",
        "model.xz.z_range=[-2, 4]",
        "model.decoration.views=[bev, cyv]",  # decorating views the model does not run
        *DECODE,
    ]
    assert_same_detections(*detections_both_ways(tiny_config(None, extra)))


def test_padded_path_with_the_height_features_and_iou_branch():
    extra = [
        "model.head.height_features=true",
        "model.head.iou_score=true",
        "model.head.position_scale=metres",
        *DECODE,
    ]
    assert_same_detections(*detections_both_ways(tiny_config(None, extra)))


@pytest.mark.parametrize("fusion", [None, 0.4])
@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("threshold", [0.2, 0.93])
def test_padded_nms_per_class_equals_nms_per_class_on_crowded_mixed_classes(fusion, seed, threshold):
    """Clusters of jittered boxes whose members carry random classes: boxes of one class
    must never suppress (or fuse with) another class's, below-threshold candidates never
    count, and the best max_boxes of all classes are kept."""
    cfg = tiny_config(
        "kitti_3class", [f"decode.box_fusion_iou={'null' if fusion is None else fusion}", "decode.max_boxes=40"]
    )
    classes, decode = cfg.model.classes, cfg.decode
    boxes, _, _ = clustered_detections(30, 12, torch.Generator().manual_seed(seed), extent=20.0)
    g = torch.Generator().manual_seed(100 + seed)
    scores, order = torch.sort(torch.rand(len(boxes), generator=g), descending=True)  # best first, as top-k gives
    boxes = boxes[order]
    class_index = torch.randint(0, len(classes), (len(boxes),), generator=g)
    valid = scores >= threshold
    want = nms_per_class(boxes[valid], scores[valid], class_index[valid], classes, decode)
    got = PaddedDetections.stack([padded_nms_per_class(boxes, scores, class_index, valid, classes, decode)])
    assert len(set(want.labels.tolist())) == 3  # every class kept
    assert len(want) == 40 if threshold < 0.5 else 10 < len(want) < 40  # max_boxes reached / not
    assert_same_boxes(want, got.frames()[0], atol=1e-6)


def test_padded_decoding_shapes_do_not_depend_on_the_data():
    cfg = tiny_config(None, ["decode.score_threshold=0.5", "decode.max_boxes=30"])
    model, task = distinct_scores(eval_model(cfg)), build_task(cfg)
    batch = two_frames(cfg)
    points, point_batch, mask = padded_batch(batch, PADDING)
    with torch.no_grad():
        output = model(points, point_batch, 2, point_mask=mask)
        full = task.predict_padded(output)
        output.cls_logits.fill_(-10.0)  # no candidate reaches the threshold
        none = task.predict_padded(output)
    assert full.boxes.shape == none.boxes.shape == (2, 30, 7)
    assert none.count.tolist() == [0, 0] and all(len(d) == 0 for d in none.frames())
    assert (none.labels == -1).all() and (none.scores == 0).all()
    real = torch.arange(30)[None] < full.count[:, None]
    assert full.count.min() > 0 and (full.labels[~real] == -1).all() and (full.labels[real] > 0).all()


def test_the_comparison_can_fail_a_point_the_mask_hides_changes_the_boxes():
    cfg = tiny_config(None, DECODE)
    model, task = distinct_scores(eval_model(cfg)), build_task(cfg)
    batch = two_frames(cfg)
    points, point_batch, mask = padded_batch(batch, PADDING)
    mask = mask.clone()
    mask[torch.nonzero(mask)[::3, 0]] = False  # a third of the points dropped
    with torch.no_grad():
        default = task.predict(model(batch.points, batch.point_batch, 2))
        padded = task.predict_padded(model(points, point_batch, 2, point_mask=mask))
    with pytest.raises(AssertionError):
        assert_same_detections(default, padded)


def test_point_mask_errors_name_the_problem():
    cfg = tiny_config()
    model = eval_model(cfg)
    batch = two_frames(cfg)
    n = batch.points.shape[0]
    with torch.no_grad(), pytest.raises(ValueError, match=r"point_mask must be a \[\d+\] bool"):
        model(batch.points, batch.point_batch, 2, point_mask=torch.ones(n))
    with torch.no_grad(), pytest.raises(ValueError, match="point_chunk"):
        model(batch.points, batch.point_batch, 2, point_mask=torch.ones(n, dtype=torch.bool), point_chunk=100)
    model.train()
    with pytest.raises(ValueError, match="evaluation mode"):
        model(batch.points, batch.point_batch, 2, point_mask=torch.ones(n, dtype=torch.bool))


@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_padded_path_has_no_operator_a_cuda_graph_cannot_capture(head, monkeypatch):
    """The static frame (masked forward and padded decoding), after a first call that fills
    the per-device constants, creates no tensor from Python data and reads nothing back to
    the host: on CUDA either breaks the graph capture, which the CPU cannot show itself."""
    from pillar_od.model import detector

    # The forward's check of point_batch's values reads them back, on the CPU only (on CUDA
    # it does not run): out of this test.
    monkeypatch.setattr(detector, "check_point_batch_values", lambda point_batch, batch_size: None)
    cfg = tiny_config("kitti_3class", [f"model.head.type={head}", *DECODE, "decode.box_fusion_iou=0.5"])
    model = distinct_scores(eval_model(cfg))
    task = build_task(cfg)
    batch = two_frames(cfg)
    points, point_batch, mask = padded_batch(batch, PADDING)

    def frame():
        with torch.no_grad():
            return task.predict_padded(model(points, point_batch, batch.batch_size, point_mask=mask))

    frame()
    with OperatorLog(FROM_HOST | READ_BACK, boolean_masks=True) as log:
        frame()
    assert log.found == []


def test_detector_with_a_capacity_gives_the_default_detections():
    cfg = tiny_config(None, ["decode.score_threshold=0.0", "decode.box_fusion_iou=0.5"])
    model = distinct_scores(eval_model(cfg))
    clouds = [make_frame(i, num_pedestrians=1).points for i in range(3)]
    default = Detector(model, cfg, "cpu")
    static = Detector(model, cfg, "cpu", capacity=20_000)
    for want, got in zip(default.detect(clouds[0].numpy()), static.detect(clouds[0].numpy())):
        assert len(want) > 0
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    prepared = [default.prepare_points(c) for c in clouds]
    for want, got in zip(default.detect_batch(prepared), static.detect_batch(prepared)):
        assert_same_boxes(want, got)
    # One buffer set per batch size; an empty cloud gives no boxes.
    assert sorted(k[0] for k in static._static) == [1, 3]
    assert len(static.detect(np.zeros((0, 5), dtype=np.float32))[0]) == 0


def test_detector_over_capacity_runs_the_default_path_with_a_warning():
    cfg = tiny_config(None, ["decode.score_threshold=0.0"])
    model = distinct_scores(eval_model(cfg))
    cloud = make_frame(0).points.numpy()
    want = Detector(model, cfg, "cpu").detect(cloud)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = Detector(model, cfg, "cpu", capacity=100).detect(cloud)
    assert any("exceed the static frame path's capacity=100" in str(w.message) for w in caught)
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a, b)


def test_compile_options_take_nested_inductor_names_dotted():
    """As torch.compile's ``options`` do: "triton.cudagraphs" is Inductor's
    ``config.triton.cudagraphs``."""
    options = {"triton.cudagraphs": False, "max_autotune": False}
    assert check_compile_options(options, compile_frame=True) == options


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"capacity": 0}, "capacity must be a positive int"),
        ({"capacity": 2.5}, "capacity must be a positive int"),
        ({"cuda_graph": True}, "needs a capacity"),
        ({"capacity": 100, "cuda_graph": True}, "needs a CUDA device"),
        ({"compile_frame": True}, "compile_frame=True needs a capacity"),
        ({"capacity": 100, "compile_options": unmasked_concat_options()}, "pass compile_frame=True"),
        (
            {"capacity": 100, "compile_frame": True, "compile_options": {"max_pointwise_cat_input": 0}},
            r"not Inductor options of this torch .*\['max_pointwise_cat_input'\]",
        ),
        (
            {"capacity": 100, "compile_frame": True, "compile_options": {"triton.cudagraph": True}},
            r"\['triton.cudagraph'\]",
        ),
        ({"capacity": 100, "compile_frame": True, "compile_options": [("a", 1)]}, "must be a dict"),
    ],
)
def test_bad_static_path_arguments_are_clear_errors(kwargs, message):
    cfg = tiny_config()
    with pytest.raises(ValueError, match=message):
        Detector(eval_model(cfg), cfg, "cpu", **kwargs)


@pytest.mark.parametrize("options", [None, unmasked_concat_options()], ids=["default", "unmasked_concat"])
def test_compiled_static_frame_is_one_graph_with_the_default_detections(options):
    """torch.compile(fullgraph=True) of the whole static frame (masked forward, padded
    decoding, our ops through their fake kernels): a graph break would raise. About a
    minute of compilation on the CPU; the second frame reuses the graph. With
    ``compile_options`` too (the CPU lowers concatenations as copies either way: this holds
    the options' path through torch.compile)."""
    cfg = tiny_config(None, ["decode.score_threshold=0.0", "decode.box_fusion_iou=0.5"])
    model = distinct_scores(eval_model(cfg))
    default = Detector(model, cfg, "cpu")
    compiled = Detector(model, cfg, "cpu", capacity=20_000, compile_frame=True, compile_options=options)
    for seed in range(2):
        prepared = default.prepare_points(make_frame(seed, num_pedestrians=1).points)
        want = default.detect_batch([prepared])[0]
        # Fused element-wise kernels round differently from the eager ones.
        assert_same_boxes(want, compiled.detect_batch([prepared])[0], atol=1e-3, score_atol=1e-4)


# --- CUDA ----------------------------------------------------------------------------------


@pytest.mark.cuda
@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_cuda_graph_replays_the_default_detections(head):
    cfg = tiny_config(
        "kitti_3class", [f"model.head.type={head}", "decode.score_threshold=0.0", "decode.box_fusion_iou=0.5"]
    )
    model = distinct_scores(eval_model(cfg))
    clouds = [make_frame(i, num_pedestrians=1).points for i in range(3)]
    default = Detector(model, cfg, "cuda")
    graph = Detector(model, cfg, "cuda", capacity=20_000, cuda_graph=True)
    for cloud in clouds:  # the first call captures, the later ones replay on new inputs
        prepared = default.prepare_points(cloud.cuda())
        # CUDA sums pillar statistics with atomics: equal to rounding.
        assert_same_boxes(default.detect_batch([prepared])[0].to("cpu"), graph.detect_batch([prepared])[0].to("cpu"))
    assert graph._static[(1, None)].graph is not None


@pytest.mark.cuda
def test_cuda_graph_under_autocast_replays_after_the_autocast_region_closed():
    """bf16: the graph's casts of the weights are captured (autocast's cache is off during
    the capture), so replays in later autocast regions equal the uncaptured static path."""
    cfg = tiny_config(None, ["decode.score_threshold=0.0"])
    model = distinct_scores(eval_model(cfg))
    clouds = [make_frame(i, num_pedestrians=1).points.cuda() for i in range(2)]
    plain = Detector(model, cfg, "cuda", capacity=20_000)
    graph = Detector(model, cfg, "cuda", capacity=20_000, cuda_graph=True)
    for cloud in [clouds[0], clouds[1], clouds[0]]:
        prepared = plain.prepare_points(cloud)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            want = plain.detect_batch([prepared])[0].to("cpu")
        with torch.autocast("cuda", dtype=torch.bfloat16):
            got = graph.detect_batch([prepared])[0].to("cpu")
        # bf16 rounding follows the float32 statistics' atomics: close, not equal.
        assert_same_boxes(want, got, atol=2e-2, score_atol=2e-3)
    assert (1, torch.bfloat16) in graph._static and graph._static[(1, torch.bfloat16)].graph is not None


@pytest.mark.cuda
@pytest.mark.parametrize("fusion", [None, 0.5], ids=["nms", "nms+fusion"])
def test_cuda_compiled_frame_in_a_graph_replays_the_compiled_frame(fusion):
    """torch.compile(fullgraph=True) of the whole static frame (through the ops' fake
    kernels), captured as a CUDA graph: no graph break, and the boxes of the same compiled
    frame run outside a graph, which is what the capture must not change.

    Not held to the default path's boxes: the compiled kernels round differently (TF32
    convolutions included), and the untrained model's boxes are metres long and overlap
    everywhere, so NMS and box fusion flip on candidates at their IoU threshold (both
    settings failed that way on an H200: 2026-12-15 with fusion, 2026-12-23 without). That
    the compiled frame computes the default path's function is the next test's claim, on
    the dense maps, where rounding stays rounding."""
    cfg = tiny_config(None, ["decode.score_threshold=0.0", f"decode.box_fusion_iou={fusion or 'null'}"])
    model = distinct_scores(eval_model(cfg))
    reference = Detector(model, cfg, "cuda", capacity=20_000, compile_frame=True)
    compiled = Detector(model, cfg, "cuda", capacity=20_000, cuda_graph=True, compile_frame=True)
    for seed in range(2):
        prepared = reference.prepare_points(make_frame(seed, num_pedestrians=1).points.cuda())
        want = reference.detect_batch([prepared])[0].to("cpu")
        assert_same_boxes(want, compiled.detect_batch([prepared])[0].to("cpu"), atol=1e-5, score_atol=1e-6)
    assert compiled._static[(1, None)].graph is not None


@pytest.mark.cuda
@pytest.mark.parametrize("options", [None, unmasked_concat_options()], ids=["default", "unmasked_concat"])
def test_cuda_compiled_masked_forward_gives_the_eager_maps(options):
    """The masked forward compiled as one graph (fullgraph=True, our ops through their fake
    kernels) computes the eager forward's head maps on a padded batch, TF32 off on both sides
    so that the tolerance measures the fused kernels' rounding alone; also with
    :func:`~pillar_od.inference.unmasked_concat_options`, which changes how CUDA lowers the
    backbone's concatenation."""
    cfg = tiny_config(None, [])
    model = eval_model(cfg).cuda()
    batch = two_frames(cfg)
    points, point_batch, mask = (t.cuda() for t in padded_batch(batch, PADDING))
    forward = lambda: model(points, point_batch, batch.batch_size, point_mask=mask)  # noqa: E731
    tf32 = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    try:
        with torch.no_grad():
            want = forward()
            got = torch.compile(forward, fullgraph=True, dynamic=False, options=options)()
    finally:
        torch.backends.cudnn.allow_tf32 = tf32
    assert_same_output(want, got, tolerance=1e-4)
