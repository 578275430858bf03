"""``fold_batch_norms``: the folded model computes the unfolded one's outputs and detections
(every foldable structure: conv + BN + ReLU, the view CNNs' residual blocks, each upsampling
form), leaves no BatchNorm2d behind, refuses a training model; the fused operator
``pillar_od::conv2d_bias_relu`` against its definition, through opcheck, and on CUDA
against the unfused convolution (bf16 and float32), including where freed memory holds NaN."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from pillar_od.inference import Detector
from pillar_od.model import PillarOD
from pillar_od.model.folding import (
    FoldedBasicBlock,
    FoldedConv2d,
    FoldedUpsample,
    _conv2d_bias_relu,
    conv2d_bias_relu,
    fold_batch_norms,
)
from pillar_od.task import HEAD_TYPES

from .conftest import tiny_config
from .scenes import make_frame
from .test_chunked_forward import assert_same_output, eval_model, two_frames
from .test_static_frames import assert_same_boxes, distinct_scores

# Each upsampling form: kernel 0 (1x1 convolution at factor 1, PatchUpsample above it) and
# the release's 3x3 transposed convolutions (a 3x3 convolution at factor 1).
UPSAMPLING = {
    "patch": [],
    "transposed3": ["model.view_net.upsample_kernel=3", "model.backbone.upsample_kernel=3"],
}


def random_affine(model: nn.Module, seed: int = 1) -> nn.Module:
    """BatchNorm scales and shifts away from 1 and 0, so a fold that dropped them would show."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.3)
    return model


def folded_pair(cfg):
    """(model, its folded copy). The heads' prediction layers are perturbed: as initialised
    (tiny weights, zero box residuals) they make maps that hardly depend on the features."""
    model = distinct_scores(random_affine(eval_model(cfg)))
    return model, fold_batch_norms(copy.deepcopy(model))


@pytest.mark.parametrize("upsampling", sorted(UPSAMPLING))
@pytest.mark.parametrize("head", sorted(HEAD_TYPES))
def test_folded_model_computes_the_unfolded_outputs(head, upsampling):
    cfg = tiny_config(None, [f"model.head.type={head}", *UPSAMPLING[upsampling]])
    model, folded = folded_pair(cfg)
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules()), "a BatchNorm2d was left unfolded"
    assert any(isinstance(m, FoldedBasicBlock) for m in folded.modules())
    assert any(isinstance(m, FoldedUpsample) for m in folded.modules()) or upsampling == "transposed3"
    batch = two_frames(cfg)
    with torch.no_grad():
        want = model(batch.points, batch.point_batch, batch.batch_size)
        got = folded(batch.points, batch.point_batch, batch.batch_size)
    assert_same_output(want, got, tolerance=2e-5)


def test_the_comparison_can_fail_a_fold_without_the_shift():
    """The check above sees a wrong fold: dropping one BatchNorm's shift changes the maps."""
    cfg = tiny_config(None, [])
    model, folded = folded_pair(cfg)
    conv = next(m for m in folded.modules() if isinstance(m, FoldedConv2d))
    conv.bias.zero_()
    batch = two_frames(cfg)
    with torch.no_grad():
        want = model(batch.points, batch.point_batch, batch.batch_size)
        got = folded(batch.points, batch.point_batch, batch.batch_size)
    with pytest.raises(AssertionError):
        assert_same_output(want, got, tolerance=2e-5)


def test_folded_parameters_are_buffers_without_gradients():
    cfg = tiny_config(None, [])
    _, folded = folded_pair(cfg)
    convs = [m for m in folded.modules() if isinstance(m, (FoldedConv2d, FoldedUpsample))]
    assert convs
    assert all(not m.weight.requires_grad and not m.bias.requires_grad for m in convs)
    assert all("weight" in dict(m.named_buffers()) for m in convs)


def test_detector_with_folded_batch_norms_gives_the_same_detections():
    cfg = tiny_config(None, ["decode.score_threshold=0.0", "decode.pre_nms_top_k=400"])
    model, _ = folded_pair(cfg)
    plain = Detector(model, cfg, "cpu", fold_batch_norm=False)
    folded = Detector(model, cfg, "cpu")  # the default
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules()), "the caller's model is left as it was"
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.model.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in plain.model.modules())
    for seed in range(2):
        prepared = plain.prepare_points(make_frame(seed, num_pedestrians=1).points)
        assert_same_boxes(
            plain.detect_batch([prepared])[0], folded.detect_batch([prepared])[0], atol=1e-3, score_atol=1e-4
        )


def test_folded_view_network_compiles_as_one_graph():
    """The fused operator through its fake kernel, under autocast too: ``fullgraph=True``
    raises on a graph break, and the compiled network computes the eager one."""
    cfg = tiny_config(None, [])
    _, folded = folded_pair(cfg)
    net = folded.view_nets.bev
    canvas = torch.randn(2, net.stages[0][0].conv1.weight.shape[1], 32, 32).contiguous(
        memory_format=torch.channels_last
    )
    compiled = torch.compile(net, fullgraph=True, dynamic=False)
    with torch.no_grad():
        torch.testing.assert_close(compiled(canvas), net(canvas), rtol=1e-4, atol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            want, got = net(canvas), compiled(canvas)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), want.float(), rtol=2e-2, atol=2e-2)


def test_folding_a_training_model_is_refused():
    model = PillarOD(tiny_config(None, []).model).train()
    with pytest.raises(ValueError, match="training mode"):
        fold_batch_norms(model)


def reference(x, weight, bias, residual, stride, padding):
    y = F.conv2d(x.double(), weight.double(), bias.double(), stride, padding)
    if residual is not None:
        y = y + residual.double()
    return torch.relu(y)


def operands(device, dtype, stride=1, channels=(16, 16), residual=False, channels_last=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    c_in, c_out = channels
    x = torch.randn(2, c_in, 12, 10, generator=g)
    weight = torch.randn(c_out, c_in, 3, 3, generator=g) / 12
    bias = torch.randn(c_out, generator=g)
    out_hw = (12 + 2 - 3) // stride + 1, (10 + 2 - 3) // stride + 1
    res = torch.randn(2, c_out, *out_hw, generator=g) if residual else None
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    move = lambda t: None if t is None else t.to(device, dtype)  # noqa: E731
    x, res = move(x).contiguous(memory_format=fmt), move(res)
    if res is not None:
        res = res.contiguous(memory_format=fmt)
    return x, move(weight).contiguous(memory_format=fmt), move(bias), res, [stride, stride], [1, 1]


CASES = {
    "same_shape": {},
    "residual": {"residual": True},
    "stride2_wider": {"stride": 2, "channels": (8, 16)},
    "contiguous": {"channels_last": False, "residual": True},
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_conv2d_bias_relu_is_its_definition_on_the_cpu(case):
    args = operands("cpu", torch.float64, **CASES[case])
    torch.testing.assert_close(conv2d_bias_relu(*args), reference(*args), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("case", sorted(CASES))
def test_conv2d_bias_relu_opcheck(case):
    torch.library.opcheck(_conv2d_bias_relu, operands("cpu", torch.float32, **CASES[case]))


def test_conv2d_bias_relu_errors_name_the_problem():
    x, weight, bias, residual, stride, padding = operands("cpu", torch.float32, residual=True)
    with pytest.raises(ValueError, match="inference only"):
        conv2d_bias_relu(x, weight.requires_grad_(), bias, residual, stride, padding)
    with pytest.raises(ValueError, match="one dtype.*residual torch.float64"):
        conv2d_bias_relu(x, weight.detach(), bias, residual.double(), stride, padding)


# --- CUDA ----------------------------------------------------------------------------------


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=["bf16", "fp32"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_cuda_conv2d_bias_relu_is_the_unfused_convolution(case, dtype):
    """cuDNN's fused call (bias, residual and ReLU in the epilogue) against the same
    convolution unfused, in float64: within the dtype's rounding (TF32 for float32)."""
    args = operands("cuda", dtype, **CASES[case])
    got = conv2d_bias_relu(*args)
    want = reference(*args)
    assert got.dtype == dtype and got.shape == want.shape
    tol = 3e-2 if dtype == torch.bfloat16 else 2e-2
    torch.testing.assert_close(got.double(), want, rtol=tol, atol=tol)


@pytest.mark.cuda
def test_cuda_conv2d_bias_relu_reads_no_uninitialised_memory():
    """The same-shape form gives cuDNN's summand a real tensor (the input), not the
    uninitialised output with a zero scale: freed blocks full of NaN, which the caching
    allocator hands the output next, leave no NaN in it."""
    args = operands("cuda", torch.bfloat16, **CASES["same_shape"])
    for _ in range(3):
        poison = torch.full_like(args[0], float("nan"))
        del poison
        out = conv2d_bias_relu(*args)
        assert torch.isfinite(out).all()


@pytest.mark.cuda
def test_cuda_compiled_folded_frame_gives_the_unfolded_detections():
    """The folded model in the compiled, captured frame (the fused operator through its fake
    kernel, one graph) against the unfolded eager detections, TF32 off."""
    cfg = tiny_config(None, ["decode.score_threshold=0.0", "decode.pre_nms_top_k=400"])
    model, _ = folded_pair(cfg)
    plain = Detector(model, cfg, "cuda", capacity=20_000, fold_batch_norm=False)
    folded = Detector(model, cfg, "cuda", capacity=20_000, cuda_graph=True, compile_frame=True)
    tf32 = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    try:
        for seed in range(2):
            prepared = plain.prepare_points(make_frame(seed, num_pedestrians=1).points.cuda())
            want = plain.detect_batch([prepared])[0].to("cpu")
            assert_same_boxes(want, folded.detect_batch([prepared])[0].to("cpu"), atol=1e-3, score_atol=1e-4)
    finally:
        torch.backends.cudnn.allow_tf32 = tf32
