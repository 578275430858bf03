"""Building blocks and the release-faithful model options: upsampling, the backbone's and
the view CNN's variants, BatchNorm settings, initialisation, the point-wise branch."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn

from pillar_od.config import BackboneConfig, ViewNetConfig
from pillar_od.model import PillarOD, layers
from pillar_od.model.backbone import PillarBackbone
from pillar_od.model.layers import (
    PatchUpsample,
    cell_linear,
    computes_in_float32_on_cuda,
    init_he_uniform,
    patch_upsample,
    set_fused_batch_norm,
    upsample,
    uses_patch_product,
)
from pillar_od.model.view_net import BasicBlock, ViewNet, set_branch_norm_cat, set_fused_residual_norm

from .conftest import tiny_config


@pytest.mark.parametrize("kernel", [0, 1, 3, 5])
@pytest.mark.parametrize("factor", [1, 2, 4, 8])
@pytest.mark.parametrize("bn_relu", [True, False])
def test_upsample_multiplies_the_size_exactly(kernel, factor, bn_relu):
    layer = upsample(4, 6, factor, kernel=kernel, bn_relu=bn_relu)
    out = layer(torch.randn(2, 4, 5, 3))
    assert out.shape == (2, 6, 5 * factor, 3 * factor)
    if not bn_relu:
        assert not any(isinstance(m, (nn.BatchNorm2d, nn.ReLU)) for m in layer.modules())


def test_upsample_kernel_3_overlaps_neighbouring_cells():
    """The release's 3x3 transposed convolution spreads one input cell over more than its
    own factor x factor block; the default (kernel = factor) does not."""
    x = torch.zeros(1, 1, 4, 4)
    x[0, 0, 1, 1] = 1.0
    for kernel, spread in ((0, 2), (3, 3)):
        layer = upsample(1, 1, 2, kernel=kernel, bn_relu=False)
        nn.init.constant_(layer.weight, 1.0)
        nn.init.zeros_(layer.bias)
        touched = torch.nonzero(layer(x)[0, 0])
        assert (touched.amax(0) - touched.amin(0) + 1).tolist() == [spread, spread]


def test_linear_upsampling_at_factor_1_passes_the_features_unchanged():
    assert isinstance(upsample(8, 8, 1, kernel=3, bn_relu=False), nn.Identity)
    assert isinstance(upsample(8, 4, 1, kernel=3, bn_relu=False), nn.Conv2d)


def test_release_backbone_has_wider_upsampling_and_a_post_concat_conv():
    config = BackboneConfig(
        layers=(1, 1, 1), channels=(8, 8, 16), upsample_channels=(8, 8, 16), upsample_kernel=3, post_concat_channels=12
    )
    net = PillarBackbone(5, config)
    out = net(torch.randn(2, 5, 16, 16))
    assert out.shape == (2, 12, 8, 8) and net.out_channels == 12 == config.out_channels
    assert net.upsamples[2][0].kernel_size == (3, 3) and net.upsamples[0][0].kernel_size == (3, 3)
    default = PillarBackbone(5, BackboneConfig(layers=(1, 1, 1), channels=(8, 8, 16)))
    assert isinstance(default.post_concat, nn.Identity) and default.out_channels == 3 * 128


def test_release_view_net_fuses_and_branches_its_second_stage_from_the_input():
    config = ViewNetConfig(
        channels=8,
        upsample_channels=8,
        upsample_kernel=3,
        upsample_bn_relu=False,
        fuse_channels=5,
        second_stage_from_input=True,
    )
    net = ViewNet(3, config).eval()
    canvas = torch.randn(1, 3, 16, 16)
    assert net(canvas).shape == (1, 5, 16, 16) and net.out_channels == 5
    assert isinstance(net.upsamples[0], nn.Identity)
    # Stage 2 reads the canvas: changing stage 1 changes only the first 8 fused inputs.
    unfused = ViewNet(3, ViewNetConfig(channels=8, upsample_channels=8, second_stage_from_input=True)).eval()
    before = unfused(canvas)
    with torch.no_grad():
        for p in unfused.stages[0].parameters():
            p.add_(0.5)
    after = unfused(canvas)
    assert not torch.allclose(before[:, :8], after[:, :8])
    torch.testing.assert_close(before[:, 8:], after[:, 8:])
    chained = ViewNet(3, ViewNetConfig(channels=8, upsample_channels=8)).eval()
    assert chained.stages[1][0].conv1.in_channels == 8 and unfused.stages[1][0].conv1.in_channels == 3


@pytest.mark.parametrize("channels_last", [True, False])
def test_cell_linear_is_the_linear_map_of_the_concatenation(channels_last):
    """Forward and backward equal ``linear(cat(parts))`` at every cell (float64), and each
    part's gradient comes back in the part's own layout: no channel slice of a
    concatenation's gradient, which is strided in channels-last."""
    g = torch.Generator().manual_seed(0)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    parts = [torch.randn(2, c, 5, 7, generator=g, dtype=torch.float64).to(memory_format=layout) for c in (3, 4, 2)]
    weight = torch.randn(6, 9, generator=g, dtype=torch.float64)
    upstream = torch.randn(2, 6, 5, 7, generator=g, dtype=torch.float64)
    results = []
    for split in (False, True):
        xs = [p.clone().requires_grad_() for p in parts]
        w = weight.clone().requires_grad_()
        if split:
            out = cell_linear(xs, w.split([3, 4, 2], dim=1))
        else:
            out = nn.functional.linear(torch.cat(xs, dim=1).permute(0, 2, 3, 1), w).permute(0, 3, 1, 2)
        out.backward(upstream)
        results.append((out.detach(), w.grad, *[x.grad for x in xs]))
        if split:
            assert out.shape == (2, 6, 5, 7)
            assert all(x.grad.is_contiguous(memory_format=layout) for x in xs)
    for got, want in zip(results[1], results[0]):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="2 parts and 1 weights"):
        cell_linear(parts[:2], [weight])


def test_cell_linear_accumulates_in_place_without_copying_the_sum():
    """After the first product every part adds into the same output (``addmm_``): an
    out-of-place ``addmm`` would first copy the running sum, a canvas-sized copy per part."""
    from ..operators import OperatorLog

    aten = torch.ops.aten
    in_place, copies = aten.addmm_.default, {aten.addmm.default, aten.copy_.default, aten.clone.default}
    parts = [torch.randn(2, c, 5, 7).to(memory_format=torch.channels_last).requires_grad_() for c in (3, 4, 2)]
    weight = torch.randn(6, 9, requires_grad=True)
    with OperatorLog({in_place, *copies}) as log:
        out = cell_linear(parts, weight.split([3, 4, 2], dim=1))
    assert log.found.count(str(in_place)) == 2
    assert not {str(op) for op in copies} & set(log.found), log.found
    out.sum().backward()  # autograd accepts the in-place sum
    assert all(p.grad is not None for p in parts) and weight.grad is not None


def test_compiled_cell_linear_keeps_the_sum_out_of_inductors_hands():
    """Compiled, the sum is one opaque operator (``pillar_od::cell_linear_sum``): Inductor
    would lower the in-place ``addmm_`` to out-of-place ``addmm``'s that copy the running sum
    first (the compiled frame's canvas-sized copies). Its forward and backward equal eager's
    in float64 with Inductor, the traced graphs hold no ``addmm``, and the parts' gradients
    keep their channels-last layout. One part needs no sum: a plain product."""
    from torch._dynamo.backends.common import aot_autograd

    g = torch.Generator().manual_seed(0)
    parts = [
        torch.randn(2, c, 5, 7, generator=g, dtype=torch.float64).to(memory_format=torch.channels_last)
        for c in (3, 4, 2)
    ]
    weight = torch.randn(6, 9, generator=g, dtype=torch.float64)
    upstream = torch.randn(2, 6, 5, 7, generator=g, dtype=torch.float64)

    def layer(xs, w):
        return torch.relu(cell_linear(xs, w.split([3, 4, 2], dim=1)))

    graphs = []

    def keep(gm, _):
        graphs.append(gm)
        return gm.forward

    def run(fn):
        xs = [p.clone().requires_grad_() for p in parts]
        w = weight.clone().requires_grad_()
        out = fn(xs, w)
        out.backward(upstream)
        return [out.detach(), w.grad, *[x.grad for x in xs]]

    torch._dynamo.reset()
    want = run(layer)
    for got, expected in zip(run(torch.compile(layer, fullgraph=True)), want):
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
        assert got.dim() != 4 or got.is_contiguous(memory_format=torch.channels_last)
    torch._dynamo.reset()
    run(torch.compile(layer, backend=aot_autograd(fw_compiler=keep, bw_compiler=keep), fullgraph=True))
    forward, backward = ({str(n.target) for n in gm.graph.nodes if n.op == "call_function"} for gm in graphs)
    assert "pillar_od.cell_linear_sum.default" in forward
    assert not any("addmm" in t for t in forward | backward), forward | backward
    graphs.clear()
    torch._dynamo.reset()
    one = torch.compile(lambda x, w: cell_linear([x], [w]), backend=aot_autograd(fw_compiler=keep), fullgraph=True)
    one(parts[0], weight[:, :3])
    assert not any("cell_linear_sum" in str(n.target) for n in graphs[0].graph.nodes)


def test_cell_linear_sum_operator_registration():
    """opcheck: schema, fake kernel (shape and dtype of the sum), autograd registration."""
    from pillar_od.model.layers import _cell_linear_sum

    g = torch.Generator().manual_seed(1)
    cells = [torch.randn(10, c, generator=g, dtype=torch.float64, requires_grad=True) for c in (3, 4)]
    weights = [torch.randn(5, c, generator=g, dtype=torch.float64, requires_grad=True) for c in (3, 4)]
    torch.library.opcheck(_cell_linear_sum, (cells, weights))
    assert torch.autograd.gradcheck(lambda *t: _cell_linear_sum(list(t[:2]), list(t[2:])), (*cells, *weights))


@pytest.mark.parametrize("part_dtype", [torch.bfloat16, torch.float32])
def test_cell_linear_under_autocast_sums_in_the_autocast_dtype(part_dtype):
    """Under bf16 autocast (the model's training and inference), with float32 weights (the
    parameters) and parts of either dtype: the sum is bf16, as autocast's product would be,
    within bf16 rounding of the float64 map; the gradients reach the float32 weight."""
    g = torch.Generator().manual_seed(0)
    parts = [torch.randn(2, c, 6, 5, generator=g).to(part_dtype).requires_grad_() for c in (8, 8, 8)]
    weight = torch.randn(4, 24, generator=g, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cell_linear(parts, weight.split(8, dim=1))
    assert out.dtype == torch.bfloat16
    want = torch.einsum("bchw,kc->bkhw", torch.cat([p.double() for p in parts], 1), weight.double())
    torch.testing.assert_close(out.double(), want, rtol=0.03, atol=0.05)
    out.float().sum().backward()
    assert weight.grad is not None and weight.grad.dtype == torch.float32


@pytest.mark.parametrize("factor", [1, 2, 4])
@pytest.mark.parametrize("channels_last", [True, False])
@pytest.mark.parametrize("bias", [True, False])
def test_patch_upsample_is_the_transposed_convolution_at_its_kernel_stride(factor, channels_last, bias):
    """Forward and backward (input, weight, bias) equal ``conv_transpose2d`` with kernel =
    stride in float64; the output is channels-last whatever the input's layout."""
    g = torch.Generator().manual_seed(factor)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    x0 = torch.randn(2, 5, 3, 7, generator=g, dtype=torch.float64).to(memory_format=layout)
    w0 = torch.randn(5, 6, factor, factor, generator=g, dtype=torch.float64)
    b0 = torch.randn(6, generator=g, dtype=torch.float64) if bias else None
    upstream = torch.randn(2, 6, 3 * factor, 7 * factor, generator=g, dtype=torch.float64)
    results = []
    for op in (lambda x, w, b: nn.functional.conv_transpose2d(x, w, b, stride=factor), patch_upsample):
        x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
        b = None if b0 is None else b0.clone().requires_grad_()
        out = op(x, w, b)
        out.backward(upstream)
        results.append((out.detach(), x.grad, w.grad) + (() if b is None else (b.grad,)))
    assert results[1][0].is_contiguous(memory_format=torch.channels_last)
    for got, want in zip(results[1], results[0]):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"expected x \[B, C_in, h, w\] and weight \[C_in, C_out, k, k\]"):
        patch_upsample(x0, w0.transpose(0, 1))


def test_kernel_stride_upsampling_is_a_patch_upsample_with_the_transposed_convolutions_state():
    layer = upsample(4, 6, 2, bn_relu=False)
    assert isinstance(layer, PatchUpsample) and isinstance(layer, nn.ConvTranspose2d)
    assert {k: v.shape for k, v in layer.state_dict().items()} == {
        k: v.shape for k, v in nn.ConvTranspose2d(4, 6, 2, stride=2).state_dict().items()
    }
    assert uses_patch_product(torch.ones(2)) and not computes_in_float32_on_cuda(torch.ones(2))


@pytest.mark.cuda
def test_patch_upsample_on_cuda_is_the_convolution_in_float32_and_the_product_in_bf16(monkeypatch):
    """With CUDA among the product's devices: in float32 the layer is cuDNN's (TF32)
    convolution itself, bit for bit; under bf16 autocast it is the matrix-product form,
    equal to the convolution to bf16 rounding, with the transposed convolution's gradients."""
    monkeypatch.setattr(layers, "PATCH_PRODUCT_DEVICES", frozenset({"cpu", "cuda"}))
    torch.manual_seed(0)
    layer = PatchUpsample(32, 16, 4).cuda()
    x = torch.randn(2, 32, 20, 24, device="cuda").to(memory_format=torch.channels_last)
    assert computes_in_float32_on_cuda(x) and not uses_patch_product(x)
    reference = nn.functional.conv_transpose2d(x, layer.weight, layer.bias, stride=4)
    assert torch.equal(layer(x), reference)
    with torch.autocast("cuda", dtype=torch.bfloat16):
        assert not computes_in_float32_on_cuda(x) and uses_patch_product(x)
        got = layer(x)
        want = nn.functional.conv_transpose2d(x, layer.weight, layer.bias, stride=4)
    assert got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got.float(), want.float(), rtol=2e-2, atol=2e-2)
    grads = []
    for form in (lambda: got, lambda: want):
        upstream = torch.randn(got.shape, device="cuda", generator=torch.Generator("cuda").manual_seed(1))
        grads.append(torch.autograd.grad((form().float() * upstream).sum(), [layer.weight], retain_graph=True)[0])
    torch.testing.assert_close(grads[0], grads[1], rtol=2e-2, atol=2e-1)


@pytest.mark.parametrize("fuse_channels", [0, 5])
@pytest.mark.parametrize("sections", [1, 2])
def test_view_net_through_a_cell_weight_is_its_output_through_that_linear_map(fuse_channels, sections):
    """``net(canvas, W)`` equals ``W`` at every cell of ``net(canvas)``, forward and
    backward (float64, training mode), with and without the release's fusing convolution
    and for a two-section (XZ) canvas."""
    torch.manual_seed(0)
    config = ViewNetConfig(embed_channels=3, channels=4, upsample_channels=3, fuse_channels=fuse_channels)
    net = ViewNet(3, config, sections=sections).double().train()
    canvas = torch.randn(2, 3, 8 * sections, 8, dtype=torch.float64).to(memory_format=torch.channels_last)
    weight = torch.randn(6, net.out_channels, dtype=torch.float64)
    upstream = torch.randn(2, 6, 8 * sections, 8, dtype=torch.float64)
    results = []
    for through in (False, True):
        net.zero_grad()
        x, w = canvas.clone().requires_grad_(), weight.clone().requires_grad_()
        if through:
            out = net(x, w)
        else:
            out = nn.functional.linear(net(x).permute(0, 2, 3, 1), w).permute(0, 3, 1, 2)
        out.backward(upstream)
        results.append((out.detach(), x.grad, w.grad, *[p.grad.clone() for p in net.parameters()]))
    for got, want in zip(results[1], results[0]):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


def test_the_model_fusing_before_the_gather_concatenates_no_view_features(monkeypatch):
    """With the fusion's first layer before the gather, the view CNNs' stage outputs are
    never concatenated: the only canvas concatenation left is the backbone's."""
    model = PillarOD(tiny_config(None, ["model.views=[bev, cyv]"]).model).train()
    cat, canvas_cats = torch.cat, []

    def counting_cat(tensors, *args, **kwargs):
        out = cat(tensors, *args, **kwargs)
        if out.dim() == 4:
            canvas_cats.append(out.shape[1])
        return out

    monkeypatch.setattr(torch, "cat", counting_cat)
    g = torch.Generator().manual_seed(0)
    points = torch.randn(400, 3 + model.config.point_features, generator=g) * 10
    point_batch = torch.arange(400) % 2
    for early, expected in ((False, 3), (True, 1)):
        canvas_cats.clear()
        model.fuse_before_gather = early
        model(points, point_batch, 2)
        assert len(canvas_cats) == expected, (early, canvas_cats)


def test_batch_norm_settings_reach_every_layer():
    model = PillarOD(tiny_config(None, ["model.bn_momentum=0.01", "model.bn_eps=1e-3"]).model)
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert norms and all(m.momentum == 0.01 and m.eps == 1e-3 for m in norms)


def test_he_uniform_initialisation_outside_the_heads():
    torch.manual_seed(0)
    model = PillarOD(tiny_config(None, ["model.init=he_uniform"]).model)
    torch.manual_seed(0)
    default = PillarOD(tiny_config(None).model)
    conv = model.backbone.blocks[2][1][0]  # 16 -> 16, 3x3: fan-in 144
    bound = math.sqrt(6 / conv.weight[0].numel())
    assert conv.weight.abs().max() <= bound and conv.weight.abs().max() > 0.9 * bound
    # torch's default bound is sqrt(1 / fan_in): a factor sqrt(6) smaller.
    assert default.backbone.blocks[2][1][0].weight.abs().max() <= math.sqrt(1 / 144)
    assert all(torch.equal(a, b) for a, b in zip(model.heads.parameters(), default.heads.parameters()))
    fuse = PillarOD(tiny_config(None, ["model.init=he_uniform", "model.view_net.fuse_channels=4"]).model)
    assert torch.count_nonzero(fuse.view_nets["bev"].fuse.bias) == 0
    module = nn.Linear(50, 3)
    init_he_uniform(module)
    assert module.weight.abs().max() <= math.sqrt(6 / 50) and torch.count_nonzero(module.bias) == 0


def test_pointwise_branch_reads_the_pointnet_output_in_the_release_layout():
    model = PillarOD(tiny_config(None, ["model.pointwise_input=pointnet"]).model)
    assert model.pointwise[0].in_features == model.config.pointnet_channels
    ours = PillarOD(tiny_config(None).model)
    assert ours.pointwise[0].in_features == ours.pointnet[0].in_features


def _twin_point_mlps(momentum, device="cpu", dtype=torch.float64):
    """Two PointMLPs with the same state, the first fused, the second not."""
    torch.manual_seed(3)
    fused = layers.PointMLP(12, 20, layers=2).to(device, dtype)
    for module in fused.modules():
        if isinstance(module, nn.BatchNorm1d):
            module.momentum = momentum
            nn.init.uniform_(module.weight, 0.5, 1.5)
            nn.init.uniform_(module.bias, -0.3, 0.3)
    plain = copy.deepcopy(fused)
    fused.fused_batch_norm, plain.fused_batch_norm = True, False
    return fused, plain


@pytest.mark.parametrize("momentum", [0.1, None])
def test_fused_point_mlp_trains_as_the_unfused_one(momentum):
    """Batch norm + ReLU fused (pillar_ext.batch_norm_relu): the same outputs, gradients of
    the input and every parameter, running statistics and batch count over three steps."""
    fused, plain = _twin_point_mlps(momentum)
    for step in range(3):
        x = (torch.randn(300, 12, dtype=torch.float64) * 2 + step).requires_grad_()
        x_plain = x.detach().clone().requires_grad_()
        out, out_plain = fused(x), plain(x_plain)
        torch.testing.assert_close(out, out_plain, rtol=1e-10, atol=1e-10)
        upstream = torch.randn_like(out)
        out.backward(upstream)
        out_plain.backward(upstream)
        torch.testing.assert_close(x.grad, x_plain.grad, rtol=1e-9, atol=1e-9)
    for (name, a), (_, b) in zip(fused.named_parameters(), plain.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-9, msg=name)
    for (name, a), (_, b) in zip(fused.named_buffers(), plain.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)
    assert int(fused[1].num_batches_tracked) == 3
    # Evaluation uses the running statistics, through the modules themselves.
    fused.eval(), plain.eval()
    x = torch.randn(50, 12, dtype=torch.float64)
    torch.testing.assert_close(fused(x), plain(x), rtol=1e-10, atol=1e-10)


def test_point_mlp_fuses_by_default_on_cuda_only():
    mlp = layers.PointMLP(4, 8)
    norm = mlp[1]
    assert not mlp._fuses(norm, torch.zeros(3, 8))
    mlp.fused_batch_norm = True
    assert mlp._fuses(norm, torch.zeros(3, 8))
    assert not mlp._fuses(norm, torch.zeros(1, 8)), "one row stays with torch, which refuses it"
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        mlp(torch.zeros(1, 4))
    mlp.eval()
    assert not mlp._fuses(norm, torch.zeros(3, 8)), "evaluation normalises with the running statistics"


@pytest.mark.cuda
def test_fused_point_mlp_on_cuda_under_bf16_autocast_trains_as_the_unfused_one():
    fused, plain = _twin_point_mlps(0.1, "cuda", torch.float32)
    fused.fused_batch_norm = None  # the default: fused on CUDA
    x = torch.randn(70_000, 12, device="cuda") * 3
    with torch.autocast("cuda", torch.bfloat16):
        out, out_plain = fused(x), plain(x)
    assert out.dtype == out_plain.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), out_plain.float(), rtol=2e-2, atol=2e-2)
    upstream = torch.randn_like(out)
    out.backward(upstream)
    out_plain.backward(upstream)
    for (name, a), (_, b) in zip(fused.named_parameters(), plain.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=3e-2, atol=3e-2 * b.grad.abs().max().item(), msg=name)
    for (name, a), (_, b) in zip(fused.named_buffers(), plain.named_buffers()):
        torch.testing.assert_close(a.float(), b.float(), rtol=1e-3, atol=1e-3, msg=name)


def _spread_batch_norms(module: nn.Module) -> None:
    """Batch norms away from the identity (weight in [0.5, 1.5], bias in [-0.3, 0.3]), so
    that a wrong scale or shift in a fused path shows."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            nn.init.uniform_(m.weight, 0.5, 1.5)
            nn.init.uniform_(m.bias, -0.3, 0.3)


def _twin_canvas_nets(device="cpu", dtype=torch.float64):
    """A view CNN and a backbone, twice with the same state: the first pair with every batch
    norm + ReLU fused (pillar_ext.batch_norm_relu on the channels-last rows), the second not."""
    torch.manual_seed(5)
    nets = nn.ModuleList(
        [
            ViewNet(6, ViewNetConfig(channels=8, upsample_channels=8, strides=(1, 2))),
            PillarBackbone(
                6,
                BackboneConfig(
                    layers=(2, 1), channels=(8, 16), strides=(2, 2), upsample_strides=(1, 2), upsample_channels=(8, 8)
                ),
            ),
        ]
    ).to(device, dtype, memory_format=torch.channels_last)
    _spread_batch_norms(nets)
    plain = copy.deepcopy(nets)
    set_fused_batch_norm(nets, True)
    set_fused_batch_norm(plain, False)
    return nets, plain


def test_fused_canvas_batch_norm_trains_as_the_unfused_one():
    """The canvases' batch norm + ReLU fused: the same outputs, gradients of the input and
    of every parameter, running statistics and batch counts over two steps, then the same
    evaluation; and the same state dict keys as the plain Sequentials had."""
    fused, plain = _twin_canvas_nets()
    calls = []
    original = layers.fused_batch_norm_relu
    try:
        layers.fused_batch_norm_relu = lambda norm, x: calls.append(x.shape) or original(norm, x)
        for step in range(2):
            x = (torch.randn(2, 6, 16, 16, dtype=torch.float64) * 2 + step).contiguous(
                memory_format=torch.channels_last
            )
            x = x.requires_grad_()
            x_plain = x.detach().clone().requires_grad_()
            outs = [fused[0](x), fused[1](x)]
            outs_plain = [plain[0](x_plain), plain[1](x_plain)]
            for out, out_plain in zip(outs, outs_plain):
                torch.testing.assert_close(out, out_plain, rtol=1e-10, atol=1e-10)
            upstream = [torch.randn_like(out) for out in outs]
            torch.autograd.backward(outs, upstream)
            torch.autograd.backward(outs_plain, upstream)
            torch.testing.assert_close(x.grad, x_plain.grad, rtol=1e-9, atol=1e-9)
    finally:
        layers.fused_batch_norm_relu = original
    # Every BasicBlock's first norm, every upsampling's and every backbone convolution's.
    assert len(calls) == 2 * (2 + 2 + 3 + 2), calls
    for (name, a), (_, b) in zip(fused.named_parameters(), plain.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-9, msg=name)
    for (name, a), (_, b) in zip(fused.named_buffers(), plain.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)
    fused.eval(), plain.eval()
    x = torch.randn(1, 6, 16, 16, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(fused[1](x), plain[1](x), rtol=1e-10, atol=1e-10)
    reference = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4), nn.ReLU())
    assert list(layers.conv_bn_relu(3, 4).state_dict()) == list(reference.state_dict())


def test_canvas_batch_norm_fuses_only_channels_last_training_canvases():
    block = layers.conv_bn_relu(3, 4)
    norm = block[1]
    cl = torch.zeros(2, 4, 3, 3).contiguous(memory_format=torch.channels_last)
    assert not layers.fuses_batch_norm(norm, cl, None), "the CPU keeps torch's batch norm by default"
    assert layers.fuses_batch_norm(norm, cl, True)
    assert not layers.fuses_batch_norm(norm, torch.zeros(1, 4, 1, 1), True), "one value per channel stays with torch"
    called = []
    original = layers.fused_batch_norm_relu
    try:
        layers.fused_batch_norm_relu = lambda n, x: called.append(1) or original(n, x)
        layers.batch_norm_relu_2d(norm, torch.randn(2, 4, 3, 3), fused=True)  # contiguous: not rows
        assert not called
        layers.batch_norm_relu_2d(
            norm, torch.randn(2, 4, 3, 3).contiguous(memory_format=torch.channels_last), fused=True
        )
        assert called
    finally:
        layers.fused_batch_norm_relu = original
    norm.eval()
    assert not layers.fuses_batch_norm(norm, cl, True), "evaluation normalises with the running statistics"


def test_synchronised_batch_norms_never_fuse():
    """Multi-process training converts every batch norm to a synchronised one (SyncBatchNorm
    on CUDA, AllReduceBatchNorm on CPUs), whose statistics are those of all processes'
    batches: the fused op, which sees only this process's rows, must not replace them, even
    when forced on."""
    from pillar_od.distributed import AllReduceBatchNorm, convert_sync_batchnorm

    rows = torch.randn(6, 4)
    canvas = torch.randn(2, 4, 3, 3).contiguous(memory_format=torch.channels_last)
    for norm in (nn.SyncBatchNorm(4), AllReduceBatchNorm(4)):
        assert not layers.fuses_batch_norm(norm, rows, True)
        assert not layers.fuses_batch_norm(norm, canvas, True)
    assert layers.fuses_batch_norm(nn.BatchNorm1d(4), rows, True)
    nets = convert_sync_batchnorm(
        nn.ModuleList([layers.PointMLP(4, 4), layers.conv_bn_relu(4, 4)]), torch.device("cpu")
    )
    set_fused_batch_norm(nets, True)
    calls = []
    original = layers.fused_batch_norm_relu
    try:
        layers.fused_batch_norm_relu = lambda n, x: calls.append(1) or original(n, x)
        nets[0](rows)
        nets[1](canvas)
    finally:
        layers.fused_batch_norm_relu = original
    assert not calls, "a synchronised batch norm went through the local fused op"


@pytest.mark.cuda
def test_fused_canvas_batch_norm_on_cuda_under_bf16_autocast_and_compile():
    """Fused (eager and compiled) against torch's batch norm, both in bf16 under autocast:
    the same outputs and running statistics; and gradients as close to a float32 run's as
    torch's own bf16 gradients are (bf16 rounding in a different order makes the two bf16
    runs differ by about as much as each differs from float32, so they are not compared
    with each other directly)."""
    fused, plain = _twin_canvas_nets("cuda", torch.float32)
    set_fused_batch_norm(fused, None)  # the default: fused on CUDA
    reference = copy.deepcopy(plain)
    compiled = copy.deepcopy(fused)
    for net in compiled:
        net.compile(dynamic=False)
    x = (torch.randn(4, 6, 64, 64, device="cuda") * 3).contiguous(memory_format=torch.channels_last)
    results = {}
    for name, nets, bf16 in (
        ("fused", fused, True),
        ("plain", plain, True),
        ("compiled", compiled, True),
        ("float32", reference, False),
    ):
        with torch.autocast("cuda", torch.bfloat16, enabled=bf16):
            outs = [net(x) for net in nets]
        # Random upstream gradients (the same for every variant): with a constant one, the
        # batch norms' backward would cancel to rounding noise.
        g = torch.Generator(device="cuda").manual_seed(9)
        upstream = [torch.randn(o.shape, device="cuda", generator=g).to(o.dtype) for o in outs]
        torch.autograd.backward(outs, upstream)
        results[name] = (outs, nets)
    outs_plain, plain_nets = results["plain"]
    reference_grads = {n: p.grad for n, p in reference.named_parameters()}
    plain_grads = {n: p.grad for n, p in plain_nets.named_parameters()}
    for variant in ("fused", "compiled"):
        variant_outs, nets = results[variant]
        for a, b in zip(variant_outs, outs_plain):
            assert a.dtype == b.dtype == torch.bfloat16
            # bf16 through several layers: a few elements differ by some units in the last
            # place (0.03 at values near 4), the mean by far less.
            torch.testing.assert_close(a.float(), b.float(), rtol=5e-2, atol=0.1)
            assert (a.float() - b.float()).abs().mean() < 5e-3
        for name, p in nets.named_parameters():
            truth = reference_grads[name]
            error, plain_error = (p.grad - truth).norm().item(), (plain_grads[name] - truth).norm().item()
            allowed = 2 * plain_error + 1e-3 * truth.norm().item()
            assert error <= allowed, f"{variant} {name}: gradient error {error:.3g}, torch's bf16 {plain_error:.3g}"
        for (name, a), (_, b) in zip(nets.named_buffers(), plain_nets.named_buffers()):
            torch.testing.assert_close(a.float(), b.float(), rtol=1e-2, atol=1e-2, msg=lambda m, n=name: f"{n}: {m}")


@pytest.mark.cuda
def test_point_mlp_pads_an_unaligned_width_on_cuda_to_the_same_product():
    torch.manual_seed(2)
    mlp = layers.PointMLP(29, 16).cuda()
    x = torch.randn(1000, 29, device="cuda")
    weight = mlp[0].weight.detach().clone().requires_grad_()
    out = mlp._first_product(x)
    assert out.shape == (1000, 16)
    expected = x.double() @ weight.double().t()
    torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-5)
    upstream = torch.randn_like(out)
    out.backward(upstream)
    (x @ weight.t()).backward(upstream)
    assert mlp[0].weight.grad.shape == (16, 29)
    torch.testing.assert_close(mlp[0].weight.grad, weight.grad, rtol=1e-5, atol=1e-4)
    with torch.autocast("cuda", torch.bfloat16):
        assert mlp._first_product(x).dtype == torch.bfloat16


def test_point_mlp_product_input_is_the_input_itself_off_cuda():
    mlp = layers.PointMLP(29, 16)
    x = torch.randn(10, 29)
    assert mlp.product_input(x) is x


@pytest.mark.cuda
def test_point_mlp_takes_its_padded_and_cast_product_input_to_the_same_output():
    """``product_input`` pads 29 columns to 32 and casts to the autocast dtype in one pass;
    the MLP given it computes exactly what it computes from the raw input, and refuses
    another width."""
    torch.manual_seed(3)
    mlp = layers.PointMLP(29, 16).cuda()
    x = torch.randn(1000, 29, device="cuda")
    for autocast in (False, True):
        with torch.autocast("cuda", torch.bfloat16, enabled=autocast):
            prepared = mlp.product_input(x)
            assert prepared.shape == (1000, 32)
            assert prepared.dtype == (torch.bfloat16 if autocast else torch.float32)
            assert torch.equal(prepared[:, 29:], torch.zeros_like(prepared[:, 29:]))
            assert torch.equal(mlp(prepared), mlp(x))
            with pytest.raises(ValueError, match="x: expected 29 columns, or 32 padded, got 30"):
                mlp(prepared[:, :30])
    aligned = layers.PointMLP(32, 16).cuda()
    y = torch.randn(10, 32, device="cuda")
    assert aligned.product_input(y) is y


def _branch_view_nets(device="cpu", dtype=torch.float64):
    """A view CNN twice with the same state, the first with branch_norm_cat on; every batch
    norm forced fused (as CUDA training runs it); and a cell weight [K, 3 x 8]."""
    torch.manual_seed(11)
    net = ViewNet(6, ViewNetConfig(channels=8, upsample_channels=8, strides=(1, 2, 2))).to(
        device, dtype, memory_format=torch.channels_last
    )
    _spread_batch_norms(net)
    apart = copy.deepcopy(net)
    set_fused_batch_norm(net, True)
    set_fused_batch_norm(apart, True)
    set_branch_norm_cat(net, True)
    weight = torch.randn(5, 24, device=device, dtype=dtype)
    return net, apart, weight


def test_branch_norm_cat_equals_the_branch_by_branch_view_net():
    """ViewNet with cell_weight: branches normalised by one op and multiplied in one product,
    against each branch's product summed: the same output, gradients (input, parameters,
    cell weight) and running statistics; and in evaluation (no fused batch norm), the
    branch-by-branch path itself."""
    together, apart, weight = _branch_view_nets()
    calls = []
    original = layers.pillar_ext.batch_norm_relu_cat
    x = (torch.randn(2, 6, 16, 16, dtype=torch.float64) * 2).contiguous(memory_format=torch.channels_last)
    results = []
    for net in (together, apart):
        xi, wi = x.clone().requires_grad_(), weight.clone().requires_grad_()
        try:
            layers.pillar_ext.batch_norm_relu_cat = lambda *a, **k: calls.append(1) or original(*a, **k)
            out = net(xi, wi)
        finally:
            layers.pillar_ext.batch_norm_relu_cat = original
        out.backward(torch.randn(out.shape, generator=torch.Generator().manual_seed(2), dtype=out.dtype))
        results.append((out, xi.grad, wi.grad))
    assert calls == [1], "the branch-by-branch net took the concatenating op, or the other did not"
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    for (name, a), (_, b) in zip(together.named_parameters(), apart.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-10, atol=1e-10, msg=name)
    for (name, a), (_, b) in zip(together.named_buffers(), apart.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)
    together.eval(), apart.eval()
    with torch.no_grad():
        assert torch.equal(together(x, weight), apart(x, weight))


def test_fuses_branch_norms_only_where_each_branch_would_fuse():
    norms = [nn.BatchNorm2d(4), nn.BatchNorm2d(4)]
    cl = torch.zeros(2, 4, 3, 3).contiguous(memory_format=torch.channels_last)
    assert layers.fuses_branch_norms(norms, [cl, cl], [True, True])
    assert not layers.fuses_branch_norms(norms, [cl, cl], [True, False]), "one branch not fused"
    assert not layers.fuses_branch_norms(norms, [cl, cl.contiguous()], [True, True]), "a contiguous canvas"
    assert not layers.fuses_branch_norms(norms, [cl, cl[:, :, :2]], [True, True]), "another cell grid"
    assert not layers.fuses_branch_norms(norms, [cl, cl.double()], [True, True]), "another dtype"
    assert not layers.fuses_branch_norms([norms[0], nn.BatchNorm2d(4, eps=1e-3)], [cl, cl], [True, True])
    assert not layers.fuses_branch_norms([norms[0], nn.SyncBatchNorm(4)], [cl, cl], [True, True])
    norms[1].eval()
    assert not layers.fuses_branch_norms(norms, [cl, cl], [True, True]), "running statistics"


@pytest.fixture
def float32_convolutions():
    """cuDNN convolutions in float32, not TF32: TF32 rounds inputs to 10 mantissa bits, so a
    last-bit difference between two equal paths can become a 1e-3 step downstream."""
    with torch.backends.cudnn.flags(enabled=True, allow_tf32=False):
        yield


@pytest.mark.cuda
def test_branch_norm_cat_on_cuda_eager_and_compiled(float32_convolutions):
    """On CUDA (the op's CUDA kernels, fused by default), float32: the one-product path,
    eager and compiled, against the branch-by-branch view net."""
    together, apart, weight = _branch_view_nets("cuda", torch.float32)
    set_fused_batch_norm(together, None)
    set_fused_batch_norm(apart, None)
    compiled = copy.deepcopy(together)
    compiled.compile(dynamic=False)
    x = (torch.randn(4, 6, 64, 64, device="cuda") * 2).contiguous(memory_format=torch.channels_last)
    g = torch.randn(4, 5, 64, 64, device="cuda")
    results = []
    for net in (together, compiled, apart):
        xi, wi = x.clone().requires_grad_(), weight.clone().requires_grad_()
        out = net(xi, wi)
        out.backward(g)
        results.append((out, xi.grad, wi.grad, net))
    *variants, (want_out, want_x, want_w, want_net) = results
    for kind, (out, gx, gw, net) in zip(("eager", "compiled"), variants):
        torch.testing.assert_close(out, want_out, rtol=1e-4, atol=1e-4, msg=lambda m, k=kind: f"{k}: {m}")
        torch.testing.assert_close(gx, want_x, rtol=1e-3, atol=1e-3 * want_x.abs().max().item())
        torch.testing.assert_close(gw, want_w, rtol=1e-3, atol=1e-3 * want_w.abs().max().item())
        for (name, a), (_, b) in zip(net.named_buffers(), want_net.named_buffers()):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4, msg=lambda m, n=name: f"{n}: {m}")


def _residual_view_nets(device="cpu", dtype=torch.float64):
    """A view CNN twice with the same state and every batch norm forced fused, the first
    with fused_residual_norm on. Stage widths 6 -> 8 give the first block a projection
    shortcut (a batch norm of its own) and the later ones identity shortcuts."""
    torch.manual_seed(12)
    net = ViewNet(6, ViewNetConfig(channels=8, upsample_channels=8, strides=(1, 2, 2), blocks=2)).to(
        device, dtype, memory_format=torch.channels_last
    )
    _spread_batch_norms(net)
    apart = copy.deepcopy(net)
    set_fused_batch_norm(net, True)
    set_fused_batch_norm(apart, True)
    set_fused_residual_norm(net, True)
    return net, apart


def test_fused_residual_norm_equals_the_separate_block_ops():
    """Basic blocks with their second batch norm, shortcut sum and ReLU as one op
    (pillar_ext.batch_norm_add_relu), against torch's batch norm, sum and ReLU: the same
    output, input gradient, parameter gradients and running statistics; the op ran once per
    block; and in evaluation the blocks take the separate ops again."""
    together, apart = _residual_view_nets()
    blocks = sum(isinstance(m, BasicBlock) for m in together.modules())
    assert blocks == 6
    calls = []
    original = layers.pillar_ext.batch_norm_add_relu
    x = (torch.randn(2, 6, 16, 16, dtype=torch.float64) * 2).contiguous(memory_format=torch.channels_last)
    results = []
    for net in (together, apart):
        xi = x.clone().requires_grad_()
        try:
            layers.pillar_ext.batch_norm_add_relu = lambda *a, **k: calls.append(1) or original(*a, **k)
            out = net(xi)
        finally:
            layers.pillar_ext.batch_norm_add_relu = original
        out.backward(torch.randn(out.shape, generator=torch.Generator().manual_seed(3), dtype=out.dtype))
        results.append((out, xi.grad))
    assert len(calls) == blocks, "the separate-op net took the op, or the other did not in every block"
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    for (name, a), (_, b) in zip(together.named_parameters(), apart.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10, msg=name)
    for (name, a), (_, b) in zip(together.named_buffers(), apart.named_buffers()):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)
    together.eval(), apart.eval()
    try:
        layers.pillar_ext.batch_norm_add_relu = lambda *a, **k: calls.append(1) or original(*a, **k)
        with torch.no_grad():
            # The running statistics agree to rounding (the op's come from invstd).
            torch.testing.assert_close(together(x), apart(x), rtol=1e-10, atol=1e-10)
    finally:
        layers.pillar_ext.batch_norm_add_relu = original
    assert len(calls) == blocks, "evaluation (running statistics) took the training op"


def test_batch_norm_add_relu_2d_falls_back_unless_both_canvases_allow_the_op():
    """A residual that is not a channels-last canvas of x's shape and dtype, or a batch
    norm that would not fuse, takes torch's ops: the same values as the op's path."""
    torch.manual_seed(13)
    norm = nn.BatchNorm2d(4).double()
    _spread_batch_norms(norm)
    x = torch.randn(2, 4, 5, 5, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
    r = torch.randn(2, 4, 5, 5, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
    calls = []
    original = layers.pillar_ext.batch_norm_add_relu
    layers.pillar_ext.batch_norm_add_relu = lambda *a, **k: calls.append(1) or original(*a, **k)
    try:
        want = layers.batch_norm_add_relu_2d(copy.deepcopy(norm), x, r, True)
        assert calls == [1]
        for residual, fused in ((r.contiguous(), True), (r, False), (r, None)):
            got = layers.batch_norm_add_relu_2d(copy.deepcopy(norm), x, residual, fused)
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        assert calls == [1], "a contiguous residual, fused=False or the CPU default took the op"
    finally:
        layers.pillar_ext.batch_norm_add_relu = original
    torch.testing.assert_close(want, torch.relu(copy.deepcopy(norm)(x) + r), rtol=1e-12, atol=1e-12)


@pytest.mark.cuda
def test_fused_residual_norm_on_cuda_eager_and_compiled(float32_convolutions):
    """On CUDA (the op's CUDA kernels, fused by default), float32 and bf16 autocast: the
    one-op blocks, eager and compiled, against the separate ops."""
    together, apart = _residual_view_nets("cuda", torch.float32)
    set_fused_batch_norm(together, None)
    set_fused_batch_norm(apart, None)
    compiled = copy.deepcopy(together)
    compiled.compile(dynamic=False)
    x = (torch.randn(4, 6, 64, 64, device="cuda") * 2).contiguous(memory_format=torch.channels_last)
    g = torch.randn(4, 24, 64, 64, device="cuda")
    results = []
    for net in (together, compiled, apart):
        xi = x.clone().requires_grad_()
        out = net(xi)
        out.backward(g)
        results.append((out, xi.grad, net))
    *variants, (want_out, want_x, want_net) = results
    for kind, (out, gx, net) in zip(("eager", "compiled"), variants):
        torch.testing.assert_close(out, want_out, rtol=1e-4, atol=1e-4, msg=lambda m, k=kind: f"{k}: {m}")
        torch.testing.assert_close(gx, want_x, rtol=1e-3, atol=1e-3 * want_x.abs().max().item())
        for (name, a), (_, b) in zip(net.named_parameters(), want_net.named_parameters()):
            scale = b.grad.abs().max().item()
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-3 * scale, msg=name)
        for (name, a), (_, b) in zip(net.named_buffers(), want_net.named_buffers()):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4, msg=name)
    with torch.autocast("cuda", torch.bfloat16):
        fused_bf16 = together(x)
        plain_bf16 = apart(x)
    assert fused_bf16.dtype == plain_bf16.dtype == torch.bfloat16
    torch.testing.assert_close(fused_bf16.float(), plain_bf16.float(), rtol=5e-2, atol=5e-2)
