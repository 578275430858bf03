"""nms_rotated / batched_nms_rotated against a brute-force greedy loop over exact IoU."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import pillar_ext
from pillar_ext.reference import nms_rotated_reference

from .geometry_oracle import clustered_detections, exact_iou, greedy_nms

IOU_TYPES = ["bev", "3d"]
requires_compiled = pytest.mark.skipif(not pillar_ext.has_compiled_ops(), reason="compiled pillar_ext._C not loaded")


def kernel_nms(boxes, scores, threshold, iou_type, labels=None, max_output=None):
    limit = -1 if max_output is None else max_output
    return torch.ops.pillar_ext.nms_rotated(boxes, scores, labels, threshold, iou_type, limit)


def reference_nms(boxes, scores, threshold, iou_type, labels=None, max_output=None):
    return nms_rotated_reference(boxes, scores, threshold, iou_type, labels, max_output)


IMPLEMENTATIONS = [
    pytest.param(kernel_nms, id="kernel", marks=requires_compiled),
    pytest.param(reference_nms, id="reference"),
]


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def clear_threshold(iou: np.ndarray, threshold: float) -> float:
    """``threshold`` moved up until no IoU lies within 1e-5 of it: there, float32 rounding
    may legitimately decide, and the brute-force oracle is float64."""
    values = iou[np.triu_indices(len(iou), 1)]
    while np.any(np.abs(values - threshold) < 1e-5):
        threshold += 3e-5
    return threshold


def scene(seed: int, objects: int = 25, per_object: int = 12):
    boxes, scores, labels = clustered_detections(objects, per_object, gen(seed), extent=25.0)
    return boxes, scores, labels


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("iou_type", IOU_TYPES)
@pytest.mark.parametrize("threshold", [0.1, 0.5, 0.7])
def test_matches_brute_force_greedy(impl, iou_type, threshold):
    boxes, scores, _ = scene(1)
    iou = exact_iou(boxes, boxes, iou_type)
    threshold = clear_threshold(iou, threshold)
    want = greedy_nms(iou, scores, threshold)
    got = impl(boxes, scores, threshold, iou_type)
    assert got.dtype == torch.int64
    assert got.tolist() == want
    assert 5 < len(want) < len(boxes)  # suppression actually happened, and not everywhere


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("iou_type", IOU_TYPES)
def test_labels_keep_classes_apart(impl, iou_type):
    boxes, scores, labels = scene(2)
    labels = torch.where(torch.rand(len(labels), generator=gen(3)) < 0.3, 3, labels)  # mixed classes in a cluster
    iou = exact_iou(boxes, boxes, iou_type)
    threshold = clear_threshold(iou, 0.3)
    want = greedy_nms(iou, scores, threshold, labels)
    got = impl(boxes, scores, threshold, iou_type, labels)
    assert got.tolist() == want
    # The same as NMS per label, merged by decreasing score.
    merged = []
    for label in labels.unique():
        idx = torch.nonzero(labels == label).flatten()
        merged += idx[impl(boxes[idx], scores[idx], threshold, iou_type)].tolist()
    merged.sort(key=lambda i: (-float(scores[i]), i))
    assert got.tolist() == merged


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("n", [0, 1, 2, 63, 64, 65, 127, 129])
def test_sizes_around_the_block_width(impl, n):
    boxes, scores, _ = clustered_detections(max(1, n // 8 + 1), 8, gen(4), extent=8.0)
    boxes, scores = boxes[:n], scores[:n]
    iou = exact_iou(boxes, boxes, "3d") if n else np.zeros((0, 0))
    threshold = clear_threshold(iou, 0.4)
    got = impl(boxes, scores, threshold, "3d")
    assert got.shape == (len(greedy_nms(iou, scores, threshold)),)
    assert got.tolist() == greedy_nms(iou, scores, threshold)


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_equal_scores_go_lower_index_first(impl):
    same = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]
    apart = [[10.0 * k, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0] for k in range(1, 6)]
    boxes = torch.tensor([same] * 4 + apart)
    scores = torch.tensor([0.5] * 9)
    # Four identical boxes: the lowest index survives; the apart ones keep index order.
    assert impl(boxes, scores, 0.5, "3d").tolist() == [0, 4, 5, 6, 7, 8]
    scores[2] = 0.9
    assert impl(boxes, scores, 0.5, "3d").tolist() == [2, 4, 5, 6, 7, 8]


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("iou_type", IOU_TYPES)
def test_suppression_needs_iou_strictly_above_the_threshold(impl, iou_type):
    # Two boxes overlapping by exactly a third in BEV (and in 3D: same z extent).
    boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0], [1.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]])
    scores = torch.tensor([0.9, 0.8])
    # The comparison uses the IoU each implementation computes: float32 in the kernels,
    # float64 in the reference.
    iou = float(pillar_ext.box_iou_bev(boxes, boxes)[0, 1] if impl is kernel_nms else 1 / 3)
    assert abs(iou - 1 / 3) < 1e-7
    assert impl(boxes, scores, iou, iou_type).tolist() == [0, 1]  # equal: kept
    assert impl(boxes, scores, math.nextafter(iou, -1.0), iou_type).tolist() == [0]


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_threshold_extremes_and_invalid_boxes(impl):
    boxes, scores, labels = scene(5, objects=4, per_object=5)
    everything = impl(boxes, scores, 1.0, "3d")
    assert sorted(everything.tolist()) == list(range(len(boxes)))
    one_per_label = impl(boxes, scores, -1.0, "3d", labels)
    assert len(one_per_label) == len(labels.unique())
    # A box with NaN or a zero size overlaps nothing: it neither suppresses nor is suppressed.
    bad = boxes.clone()
    bad[0, 0] = float("nan")
    bad[1, 3] = 0.0
    scores = scores.clone()
    scores[:2] = 2.0
    keep = impl(bad, scores, 0.2, "3d").tolist()
    assert keep[:2] == [0, 1]
    assert keep[2:] == (impl(boxes[2:], scores[2:], 0.2, "3d") + 2).tolist()


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_max_output_is_a_prefix(impl):
    boxes, scores, labels = scene(6)
    full = impl(boxes, scores, 0.5, "bev", labels)
    for limit in (0, 1, 7, len(full), len(full) + 5):
        got = impl(boxes, scores, 0.5, "bev", labels, max_output=limit)
        assert got.tolist() == full[:limit].tolist()


def test_public_functions():
    boxes, scores, labels = scene(7, objects=6, per_object=6)
    keep = pillar_ext.nms_rotated(boxes, scores, 0.5)
    assert keep.dtype == torch.int64 and keep.device == boxes.device
    assert keep.tolist() == reference_nms(boxes, scores, 0.5, "3d").tolist()
    assert (
        pillar_ext.nms_rotated(boxes, scores, 0.5, "bev", max_output=3).tolist()
        == reference_nms(boxes, scores, 0.5, "bev")[:3].tolist()
    )
    batched = pillar_ext.batched_nms_rotated(boxes, scores, labels.int(), 0.5)
    assert batched.tolist() == reference_nms(boxes, scores, 0.5, "3d", labels).tolist()
    assert pillar_ext.nms_rotated(boxes[:0], scores[:0], 0.5).shape == (0,)
    # Half-precision boxes run in float32; float64 scores keep their order.
    assert (
        pillar_ext.nms_rotated(boxes.half(), scores, 0.5).tolist()
        == pillar_ext.nms_rotated(boxes.half().float(), scores, 0.5).tolist()
    )
    close = scores.double().clone()
    close[1] = close[0] + 1e-12  # ties in float32, ordered in float64
    assert (
        pillar_ext.nms_rotated(boxes.double(), close, 0.5).tolist()
        == reference_nms(boxes.double(), close, 0.5, "3d").tolist()
    )


def padded_kernel_nms(boxes, scores, threshold, iou_type, labels=None, max_output=None):
    limit = -1 if max_output is None else max_output
    return torch.ops.pillar_ext.nms_rotated_padded(boxes, scores, labels, threshold, iou_type, limit)


def padded_reference_nms(boxes, scores, threshold, iou_type, labels=None, max_output=None):
    return nms_rotated_reference(boxes, scores, threshold, iou_type, labels, max_output, padded=True)


PADDED_IMPLEMENTATIONS = [
    pytest.param(padded_kernel_nms, id="kernel", marks=requires_compiled),
    pytest.param(padded_reference_nms, id="reference"),
]


@pytest.mark.parametrize("impl", PADDED_IMPLEMENTATIONS)
@pytest.mark.parametrize("iou_type", IOU_TYPES)
@pytest.mark.parametrize("with_labels", [False, True])
@pytest.mark.parametrize("max_output", [None, 0, 1, 7, 10_000])
def test_padded_is_the_kept_indices_then_minus_one(impl, iou_type, with_labels, max_output):
    boxes, scores, labels = scene(14, objects=8, per_object=9)
    labels = labels if with_labels else None
    iou = exact_iou(boxes, boxes, iou_type)
    threshold = clear_threshold(iou, 0.3)
    want = greedy_nms(iou, scores, threshold, labels)[: max_output if max_output is not None else None]
    got = impl(boxes, scores, threshold, iou_type, labels, max_output)
    assert got.dtype == torch.int64 and got.shape == (len(boxes),)
    assert got[: len(want)].tolist() == want
    assert (got[len(want) :] == -1).all()


@pytest.mark.parametrize("impl", PADDED_IMPLEMENTATIONS)
def test_padded_edges_no_boxes_one_box_all_suppressed(impl):
    boxes, scores, _ = scene(15, objects=1, per_object=1)
    assert impl(boxes[:0], scores[:0], 0.5, "3d").shape == (0,)
    assert impl(boxes, scores, 0.5, "3d").tolist() == [0]
    same = boxes.expand(5, 7).contiguous()
    assert impl(same, torch.linspace(0.1, 0.5, 5), 0.5, "bev").tolist() == [4, -1, -1, -1, -1]


@pytest.mark.parametrize("impl", PADDED_IMPLEMENTATIONS)
@pytest.mark.parametrize("with_labels", [False, True])
@pytest.mark.parametrize("max_output", [None, 3])
def test_padded_rows_with_negative_scores_are_padding(impl, with_labels, max_output):
    """Negative scores mark empty slots: the result is the unpadded NMS of the other rows,
    mapped back to their indices; a padding row neither survives nor suppresses, even one
    that overlaps a live box exactly (its IoU would pass any threshold)."""
    boxes, scores, labels = scene(19, objects=8, per_object=9)
    labels = labels if with_labels else None
    padding = torch.rand(len(boxes), generator=gen(40)) < 0.5
    padding[0] = False
    scores = torch.where(padding, -torch.rand(len(boxes), generator=gen(41)) - 1e-3, scores)
    twin = int(torch.nonzero(padding)[0])
    boxes = boxes.clone()
    boxes[twin] = boxes[0]  # a padding copy of a live box
    if labels is not None:
        labels = labels.clone()
        labels[twin] = labels[0]
    live = torch.nonzero(~padding).flatten()
    sub_labels = None if labels is None else labels[live]
    want = live[reference_nms(boxes[live], scores[live], 0.4, "3d", sub_labels)]
    want = want[: max_output if max_output is not None else None]
    got = impl(boxes, scores, 0.4, "3d", labels, max_output)
    assert got.shape == (len(boxes),)
    assert got[: len(want)].tolist() == want.tolist() and (got[len(want) :] == -1).all()
    assert 0 in want.tolist() and twin not in got.tolist()
    # Every row padding: nothing kept. NaN is not negative: it stays (and sorts first).
    assert (impl(boxes, -scores.abs() - 1, 0.4, "3d", labels) == -1).all()
    nan = scores.clone()
    nan[twin] = float("nan")
    assert impl(boxes, nan, 0.4, "3d", labels)[0] == twin


def test_padded_public_functions():
    boxes, scores, labels = scene(16, objects=6, per_object=6)
    keep = pillar_ext.batched_nms_rotated(boxes, scores, labels, 0.4, max_output=9)
    padded = pillar_ext.batched_nms_rotated(boxes, scores, labels, 0.4, max_output=9, padded=True)
    assert padded.shape == (len(boxes),) and torch.equal(padded[: len(keep)], keep)
    assert (padded[len(keep) :] == -1).all()
    single = pillar_ext.nms_rotated(boxes, scores, 0.4, "bev", padded=True)
    assert single.tolist() == padded_reference_nms(boxes, scores, 0.4, "bev").tolist()


@requires_compiled
def test_padded_torch_compile_fullgraph_has_static_shapes():
    boxes, scores, labels = scene(18, objects=5, per_object=6)

    @torch.compile(fullgraph=True, dynamic=False)
    def detect(b, s, l):
        keep = pillar_ext.batched_nms_rotated(b, s, l, 0.4, padded=True)
        return keep, keep.shape[0]

    keep, n = detect(boxes, scores, labels)
    assert n == len(boxes)
    assert torch.equal(keep, pillar_ext.batched_nms_rotated(boxes, scores, labels, 0.4, padded=True))


@requires_compiled
@pytest.mark.parametrize("iou_type", IOU_TYPES)
def test_kernel_matches_reference_on_random_scenes(iou_type):
    for seed in range(3):
        boxes, scores, labels = scene(10 + seed, objects=30, per_object=10)
        iou = exact_iou(boxes, boxes, iou_type)
        threshold = clear_threshold(iou, 0.25 + 0.2 * seed)
        assert (
            kernel_nms(boxes, scores, threshold, iou_type, labels).tolist()
            == reference_nms(boxes, scores, threshold, iou_type, labels).tolist()
        )


@requires_compiled
@pytest.mark.parametrize("op", ["nms_rotated", "nms_rotated_padded"])
@pytest.mark.parametrize("with_labels", [False, True])
def test_opcheck(op, with_labels):
    boxes, scores, labels = scene(8, objects=4, per_object=5)
    args = (boxes, scores, labels if with_labels else None, 0.3, "3d", -1)
    torch.library.opcheck(getattr(torch.ops.pillar_ext, op).default, args)


@requires_compiled
def test_torch_compile_fullgraph():
    boxes, scores, labels = scene(9, objects=5, per_object=6)

    @torch.compile(fullgraph=True)
    def detect(b, s, l):
        return pillar_ext.batched_nms_rotated(b, s, l, 0.4, max_output=10)

    assert (
        detect(boxes, scores, labels).tolist()
        == pillar_ext.batched_nms_rotated(boxes, scores, labels, 0.4, max_output=10).tolist()
    )


def test_autocast():
    boxes, scores, _ = scene(11, objects=5, per_object=6)
    want = pillar_ext.nms_rotated(boxes, scores, 0.4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert pillar_ext.nms_rotated(boxes, scores, 0.4).tolist() == want.tolist()


BAD_ARGUMENTS = [
    (lambda b, s, l: pillar_ext.nms_rotated(b[0], s, 0.5), ValueError, "boxes must have 2 dimensions"),
    (lambda b, s, l: pillar_ext.nms_rotated(b, s[:-1], 0.5), ValueError, "scores must have one entry per row of boxes"),
    (lambda b, s, l: pillar_ext.nms_rotated(b, s[:, None], 0.5), ValueError, "scores must have 1 dimensions"),
    (lambda b, s, l: pillar_ext.nms_rotated(b.long(), s, 0.5), ValueError, "boxes must have dtype"),
    (lambda b, s, l: pillar_ext.nms_rotated(b, s, float("nan")), ValueError, "iou_threshold"),
    (lambda b, s, l: pillar_ext.nms_rotated(b, s, 0.5, "2d"), ValueError, "iou_type"),
    (lambda b, s, l: pillar_ext.nms_rotated(b, s, 0.5, max_output=-1), ValueError, "max_output"),
    (lambda b, s, l: pillar_ext.nms_rotated(b, s.to("meta"), 0.5), ValueError, "one device"),
    (lambda b, s, l: pillar_ext.batched_nms_rotated(b, s, l.float(), 0.5), ValueError, "labels must have dtype"),
    (lambda b, s, l: pillar_ext.batched_nms_rotated(b, s, l[:-1], 0.5), ValueError, "labels must have one entry"),
]


@pytest.mark.parametrize("call, error, message", BAD_ARGUMENTS)
def test_bad_arguments_raise_naming_the_argument(call, error, message):
    boxes, scores, labels = scene(12, objects=2, per_object=3)
    with pytest.raises(error, match=message):
        call(boxes, scores, labels)


@requires_compiled
@pytest.mark.parametrize(
    "args, message",
    [
        (lambda b, s, l: (b[:, :6], s, None, 0.5, "3d", -1), "boxes must have shape"),
        (lambda b, s, l: (b, s[:-1], None, 0.5, "3d", -1), "scores must have shape"),
        (lambda b, s, l: (b, s.half(), None, 0.5, "3d", -1), "scores must be float32"),
        (lambda b, s, l: (b, s, l.int(), 0.5, "3d", -1), "labels must be int64"),
        (lambda b, s, l: (b, s, None, 0.5, "2d", -1), "iou_type"),
        (lambda b, s, l: (b, s, None, 0.5, "3d", -2), "max_output"),
    ],
)
def test_kernel_checks_name_the_argument(args, message):
    boxes, scores, labels = scene(13, objects=2, per_object=3)
    with pytest.raises(RuntimeError, match=message):
        torch.ops.pillar_ext.nms_rotated(*args(boxes, scores, labels))


# --- CUDA ----------------------------------------------------------------------------------


@pytest.mark.cuda
@pytest.mark.parametrize("iou_type", IOU_TYPES)
@pytest.mark.parametrize("with_labels", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu_kernel_exactly(iou_type, with_labels, dtype):
    # Waymo scale: 4,096 detections around 200 objects, plus sizes around the block width.
    boxes, scores, labels = clustered_detections(205, 20, gen(20), extent=75.0)
    boxes, scores, labels = boxes[:4096].to(dtype), scores[:4096], labels[:4096]
    labels = labels if with_labels else None
    ious = (
        pillar_ext.box_iou_3d(boxes[:64], boxes[:64])
        if iou_type == "3d"
        else pillar_ext.box_iou_bev(boxes[:64], boxes[:64])
    )
    # Thresholds equal to IoU values that occur: the strict comparison decides there.
    thresholds = [0.1, 0.5, 0.7] + ious[ious > 0.05].flatten()[:3].double().tolist()
    for n in (4096, 1, 63, 64, 65, 1000):
        for threshold in thresholds:
            cpu = kernel_nms(boxes[:n], scores[:n], threshold, iou_type, None if labels is None else labels[:n])
            cuda = kernel_nms(
                boxes[:n].cuda(), scores[:n].cuda(), threshold, iou_type, None if labels is None else labels[:n].cuda()
            )
            assert cuda.device.type == "cuda" and cuda.dtype == torch.int64
            assert torch.equal(cuda.cpu(), cpu), (n, threshold)
            # Padded, also with padding rows (negative scores: 0, 30 or 97% of them, so
            # that the live prefix ends inside and at the edges of the 64-box tiles).
            for padding in (0.0, 0.3, 0.97):
                marked = torch.where(torch.rand(n, generator=gen(n)) < padding, -1.0, scores[:n])
                for limit in (None, 0, 50):
                    args = (threshold, iou_type, None if labels is None else labels[:n], limit)
                    cpu_padded = padded_kernel_nms(boxes[:n], marked, *args)
                    cuda_args = (threshold, iou_type, None if labels is None else labels[:n].cuda(), limit)
                    cuda_padded = padded_kernel_nms(boxes[:n].cuda(), marked.cuda(), *cuda_args)
                    assert torch.equal(cuda_padded.cpu(), cpu_padded), (n, threshold, limit, padding)


@pytest.mark.cuda
def test_cuda_padded_nms_runs_inside_a_cuda_graph():
    """No host synchronisation: the op can be captured, and the replay follows new inputs."""
    boxes, scores, labels = clustered_detections(60, 10, gen(22), extent=40.0)
    b, s, l = boxes.cuda(), scores.cuda(), labels.cuda()
    pillar_ext.batched_nms_rotated(b, s, l, 0.5, padded=True)  # warm-up outside the capture
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        keep = pillar_ext.batched_nms_rotated(b, s, l, 0.5, padded=True)
    for seed in range(3):
        fresh = torch.rand(len(scores), generator=gen(30 + seed))
        s.copy_(fresh)
        graph.replay()
        assert torch.equal(keep.cpu(), pillar_ext.batched_nms_rotated(boxes, fresh, labels, 0.5, padded=True))


@pytest.mark.cuda
def test_cuda_public_functions_and_edges():
    boxes, scores, labels = clustered_detections(40, 10, gen(21), extent=30.0)
    b, s, l = boxes.cuda(), scores.cuda(), labels.cuda()
    for limit in (None, 0, 5, 1000):
        assert torch.equal(
            pillar_ext.batched_nms_rotated(b, s, l, 0.5, max_output=limit).cpu(),
            pillar_ext.batched_nms_rotated(boxes, scores, labels, 0.5, max_output=limit),
        )
    assert pillar_ext.nms_rotated(b[:0], s[:0], 0.5).device.type == "cuda"
    assert pillar_ext.nms_rotated(b[:0], s[:0], 0.5).shape == (0,)
    equal = torch.full_like(s, 0.5)
    assert torch.equal(pillar_ext.nms_rotated(b, equal, 0.5).cpu(), pillar_ext.nms_rotated(boxes, equal.cpu(), 0.5))
    torch.library.opcheck(torch.ops.pillar_ext.nms_rotated.default, (b[:50], s[:50], l[:50], 0.3, "3d", -1))
    torch.library.opcheck(torch.ops.pillar_ext.nms_rotated_padded.default, (b[:50], s[:50], l[:50], 0.3, "3d", -1))
    with pytest.raises(RuntimeError, match="at most"):
        pillar_ext.nms_rotated(torch.zeros(360449, 7, device="cuda"), torch.zeros(360449, device="cuda"), 0.5)
