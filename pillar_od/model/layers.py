"""Small building blocks shared by the networks: conv + BN + ReLU, upsampling, point MLPs,
and the model-wide BatchNorm settings and weight initialisation."""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

import pillar_ext


def conv_bn_relu(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1) -> LayerBNReLU:
    """A ``kernel x kernel`` convolution (no bias: BN follows), BatchNorm, ReLU."""
    return LayerBNReLU(
        nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2, bias=False), out_channels
    )


class LayerBNReLU(nn.Sequential):
    """``Sequential(layer, BatchNorm2d, ReLU)`` over canvases ``[B, C, H, W]``, with the same
    children, parameters and state dict as that Sequential; in training on CUDA the batch
    norm and the ReLU are one op (:func:`batch_norm_relu_2d`). ``fused_batch_norm`` as in
    :class:`PointMLP`."""

    def __init__(self, layer: nn.Module, out_channels: int):
        super().__init__(layer, nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))
        self.fused_batch_norm: bool | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return batch_norm_relu_2d(cast(nn.BatchNorm2d, self[1]), self[0](x), self.fused_batch_norm)


def fuses_batch_norm(norm: nn.modules.batchnorm._BatchNorm, x: torch.Tensor, fused: bool | None) -> bool:
    """Whether ``norm`` + ReLU on ``x`` can run as :func:`fused_batch_norm_relu`: a training
    batch norm (batch statistics) with an affine transform, on CUDA unless ``fused`` says
    otherwise, over at least 2 rows (fewer stay with torch's batch norm, which answers them
    as it always has: an error for 1 row, an empty output for none; the op refuses both).

    Only the local batch norms (``BatchNorm1d``, ``BatchNorm2d``) fuse, whatever ``fused``
    says: the op's statistics are this process's batch, and a synchronised batch norm
    (``SyncBatchNorm`` in multi-GPU training, :class:`pillar_od.distributed.
    AllReduceBatchNorm` on CPUs) must normalise by those of every process's batch."""
    if not isinstance(norm, (nn.BatchNorm1d, nn.BatchNorm2d)):
        return False
    wanted = x.is_cuda if fused is None else fused
    uses_batch_statistics = norm.training or norm.running_mean is None
    affine = norm.weight is not None and norm.bias is not None
    rows = x.shape[0] if x.dim() == 2 else x.numel() // max(x.shape[1], 1)
    return wanted and uses_batch_statistics and affine and rows >= 2


def batch_norm_relu_2d(norm: nn.BatchNorm2d, x: torch.Tensor, fused: bool | None = None) -> torch.Tensor:
    """``relu(norm(x))`` for a canvas ``x [B, C, H, W]``. A channels-last canvas is, in memory,
    the rows ``[B * H * W, C]`` of :func:`pillar_ext.batch_norm_relu`, so where
    :func:`fuses_batch_norm` allows it goes through that op as a view, no copy, and comes
    back channels-last. Why: at the view CNNs' full resolution (``[8, 128, 512, 512]`` bf16,
    0.54 GB a tensor) the op's forward + backward took 1.27 ms where Inductor's compiled
    batch norm + ReLU took 1.65 (H200, ``tools/bench_ops.py --only canvas``, 2026-12-25,
    docs/benchmarks.md). Other layouts, evaluation mode and the CPU by default take torch's
    batch norm and ReLU."""
    channels_last = x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last)
    if not (channels_last and fuses_batch_norm(norm, x, fused)):
        return norm(x).relu_()  # in place, as nn.ReLU(inplace=True): the norm's backward needs only its input
    b, c, h, w = x.shape
    rows = fused_batch_norm_relu(norm, x.permute(0, 2, 3, 1).reshape(b * h * w, c))
    return rows.view(b, h, w, c).permute(0, 3, 1, 2)


def batch_norm_add_relu_2d(
    norm: nn.BatchNorm2d, x: torch.Tensor, residual: torch.Tensor, fused: bool | None = None
) -> torch.Tensor:
    """``relu(norm(x) + residual)`` for canvases ``x, residual [B, C, H, W]`` (a basic block's
    second batch norm, shortcut sum and ReLU). Where :func:`batch_norm_relu_2d` would fuse
    and the residual is a channels-last canvas of ``x``'s shape and dtype too, both go
    through :func:`pillar_ext.batch_norm_add_relu` as ``[B * H * W, C]`` rows (views, no
    copy), and ``norm``'s running statistics advance as its own forward would advance them;
    otherwise torch's batch norm, the sum and an in-place ReLU."""
    fusable = (
        x.dim() == 4
        and x.is_contiguous(memory_format=torch.channels_last)
        and residual.shape == x.shape
        and residual.dtype == x.dtype
        and residual.is_contiguous(memory_format=torch.channels_last)
        and fuses_batch_norm(norm, x, fused)
    )
    if not fusable:
        return (norm(x) + residual).relu_()
    b, c, h, w = x.shape
    rows, residual_rows = (t.permute(0, 2, 3, 1).reshape(b * h * w, c) for t in (x, residual))
    out, mean, invstd = pillar_ext.batch_norm_add_relu(rows, residual_rows, norm.weight, norm.bias, eps=norm.eps)
    _advance_running_statistics(norm, mean, invstd, b * h * w)
    return out.view(b, h, w, c).permute(0, 3, 1, 2)


def upsample(in_channels: int, out_channels: int, factor: int, kernel: int = 0, bn_relu: bool = True) -> nn.Module:
    """Upsampling by an integer ``factor``: ``[B, in, H, W] -> [B, out, H * factor, W * factor]``.

    ``kernel`` 0: a transposed convolution with kernel = stride = factor, so output cells
    never overlap (a 1x1 convolution when ``factor`` is 1). An odd ``kernel`` (the released
    code's 3): a ``kernel x kernel`` transposed convolution at stride ``factor``, padded so
    that the output is exactly ``factor`` times the input (TensorFlow's "same"); at factor 1
    that is a plain ``kernel x kernel`` convolution.

    ``bn_relu``: BatchNorm and ReLU follow (no bias then). Without them the layer is linear
    with a bias, and at factor 1 with ``in == out`` channels it is the identity (the
    release's view CNNs pass their stride-1 stage on unchanged).
    """
    if not bn_relu and factor == 1 and in_channels == out_channels:
        return nn.Identity()
    bias = not bn_relu
    layer: nn.Module
    if kernel == 0:
        if factor == 1:
            layer = nn.Conv2d(in_channels, out_channels, 1, bias=bias)
        else:
            layer = PatchUpsample(in_channels, out_channels, factor, bias=bias)
    elif factor == 1:
        layer = nn.Conv2d(in_channels, out_channels, kernel, padding=kernel // 2, bias=bias)
    else:
        # Output (H - 1) * s - 2 p + k + q = H * s  <=>  2 p - q = k - s, with 0 <= q < s.
        excess = kernel - factor
        padding = max(0, (excess + 1) // 2)
        output_padding = 2 * padding - excess
        layer = nn.ConvTranspose2d(
            in_channels, out_channels, kernel, stride=factor, padding=padding, output_padding=output_padding, bias=bias
        )
    if not bn_relu:
        return layer
    return LayerBNReLU(layer, out_channels)


class PointMLP(nn.Sequential):
    """Shared per-point MLP: ``[N, in] -> [N, out]`` through ``layers`` x (Linear, BN, ReLU).

    This is the PointNet of the paper before the max-pool, which the scatter performs.

    In training on CUDA each BatchNorm1d + ReLU runs as one fused op,
    :func:`pillar_ext.batch_norm_relu` (:func:`fused_batch_norm_relu`): two passes over the
    ``[N, C]`` activations forward and two backward, where torch's batch norm and a separate
    ReLU take seven, the slowest of them its statistics kernel. The modules, their
    parameters, buffers and state dict are those of the unfused MLP, and so is the result up
    to float rounding. ``fused_batch_norm``: None (default) fuses on CUDA only; True or False
    forces it either way (tests; the CPU kernel exists too)."""

    def __init__(self, in_channels: int, out_channels: int, layers: int = 1):
        modules = []
        for i in range(layers):
            modules += [
                nn.Linear(in_channels if i == 0 else out_channels, out_channels, bias=False),
                nn.BatchNorm1d(out_channels),
                nn.ReLU(inplace=True),
            ]
        super().__init__(*modules)
        self.out_channels = out_channels
        self.fused_batch_norm: bool | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Written out rather than Sequential's forward, so that ``Module.compile`` has a frame
        # to trace: Dynamo skips frames in torch's own files, Sequential.forward among them, so
        # a compiled Sequential would run eagerly (torch 2.13).
        return self.after_first_linear(self._first_product(x))

    def _first_product(self, x: torch.Tensor) -> torch.Tensor:
        """The first linear layer. On CUDA an input width that is not a multiple of 8 (the
        decorated points' 29 features) is padded with zero columns, and the weight with
        zero columns to match: the same product, but rows of 16-byte multiples, without
        which cuBLAS takes its unvectorised kernels (``align1``: 1.1 ms of the batch-8
        training step on an H100, for about 0.1 ms of arithmetic; 2026-12-25,
        docs/benchmarks.md). The weight's gradient is the padded one's first columns."""
        linear = cast(nn.Linear, self[0])
        pad = -linear.in_features % 8
        if not (x.is_cuda and pad):
            return linear(x)
        if x.shape[1] == linear.in_features:
            x = nn.functional.pad(x, (0, pad))
        elif x.shape[1] != linear.in_features + pad:
            raise ValueError(
                f"x: expected {linear.in_features} columns, or {linear.in_features + pad} padded, got {x.shape[1]}"
            )
        return nn.functional.linear(x, nn.functional.pad(linear.weight, (0, pad)), linear.bias)

    def product_input(self, x: torch.Tensor) -> torch.Tensor:
        """``x [N, in]`` as :meth:`_first_product` takes it on CUDA: padded with zero columns to
        a multiple of 8 and, under CUDA autocast, in its dtype, made in one pass. For an input
        that several MLPs read (the decorated points feed the PointNet and the point-wise
        branch), so that each does not pad and cast it again (0.3 ms of the batch-8 training
        step on an H100, 2026-12-25). Elsewhere, or for a width already aligned, ``x`` itself."""
        in_features = cast(nn.Linear, self[0]).in_features
        pad = -in_features % 8
        if not (x.is_cuda and pad) or x.shape[1] != in_features:
            return x
        dtype = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else x.dtype
        out = x.new_zeros((x.shape[0], x.shape[1] + pad), dtype=dtype)
        out[:, : x.shape[1]] = x
        return out

    def after_first_linear(self, x: torch.Tensor) -> torch.Tensor:
        """The MLP given its first linear layer's output ``x [N, out]`` (the fusion computes
        that product in parts: :meth:`pillar_od.model.PillarOD._fuse`)."""
        layers = list(self)
        for i in range(0, len(layers), 3):
            linear, norm, relu = layers[i : i + 3]
            if i > 0:
                x = linear(x)
            if self._fuses(cast(nn.BatchNorm1d, norm), x):
                x = fused_batch_norm_relu(cast(nn.BatchNorm1d, norm), x)
            else:
                x = relu(norm(x))
        return x

    def _fuses(self, norm: nn.BatchNorm1d, x: torch.Tensor) -> bool:
        """Whether ``norm`` + ReLU run as :func:`fused_batch_norm_relu` on ``x``
        (:func:`fuses_batch_norm` with :attr:`fused_batch_norm`)."""
        return fuses_batch_norm(norm, x, self.fused_batch_norm)


def fused_batch_norm_relu(norm: nn.modules.batchnorm._BatchNorm, x: torch.Tensor) -> torch.Tensor:
    """``relu(norm(x))`` for a batch norm ``norm`` that normalises the rows ``x [N, C]`` with
    its batch statistics (a BatchNorm1d's input, or a BatchNorm2d's channels-last canvas as
    rows), through :func:`pillar_ext.batch_norm_relu`; ``norm``'s running statistics and
    batch count advance as torch's batch norm advances them (momentum, or the cumulative
    average when ``momentum`` is None; the unbiased batch variance)."""
    out, mean, invstd = pillar_ext.batch_norm_relu(x, norm.weight, norm.bias, eps=norm.eps)
    _advance_running_statistics(norm, mean, invstd, x.shape[0])
    return out


def _advance_running_statistics(
    norm: nn.modules.batchnorm._BatchNorm, mean: torch.Tensor, invstd: torch.Tensor, rows: int
) -> None:
    """``norm``'s running statistics and batch count after a training batch of ``rows`` rows
    with these batch statistics, as torch's batch norm advances them."""
    if not (norm.training and norm.track_running_stats and norm.running_mean is not None):
        return
    with torch.no_grad():
        assert norm.num_batches_tracked is not None and norm.running_var is not None
        norm.num_batches_tracked.add_(1)
        factor: float | torch.Tensor = norm.momentum if norm.momentum is not None else 0.0
        if norm.momentum is None:  # the weight as a tensor on the device: no read-back
            factor = norm.num_batches_tracked.to(mean.dtype).reciprocal()
        # The biased variance back from invstd = 1 / sqrt(var + eps) (the op's saved
        # statistic, as torch's own batch norm saves it), then made unbiased.
        variance = (invstd.double().pow(-2) - norm.eps).clamp_min(0) * (rows / (rows - 1))
        norm.running_mean.lerp_(mean.to(norm.running_mean.dtype), factor)
        norm.running_var.lerp_(variance.to(norm.running_var.dtype), factor)


def fuses_branch_norms(
    norms: Sequence[nn.modules.batchnorm._BatchNorm], parts: Sequence[torch.Tensor], fused: Sequence[bool | None]
) -> bool:
    """Whether :func:`normalised_cell_linear` can take the canvases ``parts`` with their
    batch norms ``norms``: each pair as :func:`batch_norm_relu_2d` would fuse it (a
    channels-last canvas, :func:`fuses_batch_norm` with that layer's ``fused`` flag), all
    of one shape but channels, dtype and ``eps`` (the op normalises them in one call)."""
    first = parts[0]
    return all(
        part.dim() == 4
        and part.is_contiguous(memory_format=torch.channels_last)
        and (part.shape[0], part.shape[2], part.shape[3]) == (first.shape[0], first.shape[2], first.shape[3])
        and part.dtype == first.dtype
        and norm.eps == norms[0].eps
        and fuses_batch_norm(norm, part, flag)
        for norm, part, flag in zip(norms, parts, fused)
    )


def normalised_cell_linear(
    norms: Sequence[nn.BatchNorm2d], parts: Sequence[torch.Tensor], weight: torch.Tensor
) -> torch.Tensor:
    """``cell_linear([relu(norm(part)) ...], weight.split(...))`` (``[B, K, H, W]``) for
    channels-last canvases ``parts [B, C_k, H, W]`` that :func:`fuses_branch_norms` allows:
    the branches' batch norms + ReLU write one ``[B * H * W, sum C_k]`` matrix
    (:func:`pillar_ext.batch_norm_relu_cat`), and ``weight [K, sum C_k]`` multiplies it in
    one product. Against a product per branch summed in place, the canvas-sized sum is
    written once instead of read and written once per further branch, forward and
    backward, and the weight gradient is one product too. Each norm's running statistics
    advance as its own batch norm would advance them."""
    b, _, h, w = parts[0].shape
    rows = [part.permute(0, 2, 3, 1).reshape(b * h * w, part.shape[1]) for part in parts]
    gamma = torch.cat([cast(torch.Tensor, norm.weight) for norm in norms])
    beta = torch.cat([cast(torch.Tensor, norm.bias) for norm in norms])
    out, mean, invstd = pillar_ext.batch_norm_relu_cat(rows, gamma, beta, eps=norms[0].eps)
    sizes = [part.shape[1] for part in parts]
    for norm, m, s in zip(norms, mean.split(sizes), invstd.split(sizes)):
        _advance_running_statistics(norm, m, s, b * h * w)
    return (out @ weight.t()).reshape(b, h, w, -1).permute(0, 3, 1, 2)


_FUSED_FLAG = "fused_batch_norm"


def set_fused_batch_norm(module: nn.Module, fused: bool | None) -> None:
    """Sets ``fused_batch_norm`` (None: CUDA only; True; False) on every module under
    ``module`` that has one: :class:`PointMLP`, :class:`LayerBNReLU` and the view CNNs'
    basic blocks."""
    for m in module.modules():
        if hasattr(m, _FUSED_FLAG):
            setattr(m, _FUSED_FLAG, fused)  # (Module's attribute typing knows no plain flags)


def cell_linear(parts: Sequence[torch.Tensor], weights: Sequence[torch.Tensor]) -> torch.Tensor:
    """``[B, K, H, W]``: at every cell, ``sum_k weights[k] @ parts[k][b, :, h, w]``, i.e. the
    linear map ``cat(weights, 1)`` of the channel concatenation of ``parts``, without making
    that concatenation. ``parts[k]``: ``[B, C_k, H, W]``; ``weights[k]``: ``[K, C_k]``.

    Matrix products over the cells (``mm``, then ``addmm_`` accumulating into the same
    output in place; under torch.compile one operator, ``pillar_od::cell_linear_sum``, that
    does the same), not 1 x 1 convolutions: cuDNN convolutions use TF32 in float32 by default,
    matrix products do not, so float32 keeps the precision of a linear layer. For
    channels-last parts the cells are a view (no copy), and so is the channels-last output.

    Why not concatenate: the concatenation is written and read once more over the whole
    canvas, its backward hands each part a channel slice of the gradient (strided in
    channels-last, which the following ReLU and batch-norm backward passes take at the slow
    strided rate, or copy), and the compiled graph evaluates every part's producer at each
    element of a fused concatenation.
    """
    if not parts or len(parts) != len(weights):
        raise ValueError(f"cell_linear: {len(parts)} parts and {len(weights)} weights; expected as many, at least one")
    b, _, h, w = parts[0].shape
    cells = [part.permute(0, 2, 3, 1).reshape(b * h * w, part.shape[1]) for part in parts]
    if len(cells) > 1 and torch.compiler.is_compiling():
        # Inductor would turn the in-place sum below into out-of-place addmm's, each
        # copying the running sum first: the compiled frame's four canvas-sized copies
        # (memcpy128, 0.135 ms a bf16 frame on an H200), which were gone with this op in
        # the next profile (2026-12-24, docs/benchmarks.md). The op keeps the sum out of
        # Inductor's reach. Autocast does not look into the op: its operands get the dtype
        # the products would have had.
        dtype = _product_dtype(cells[0], weights[0])
        out = _cell_linear_sum([c.to(dtype) for c in cells], [wt.to(dtype) for wt in weights])
    else:
        out = _sum_of_products(cells, weights)
    return out.reshape(b, h, w, -1).permute(0, 3, 1, 2)


def _sum_of_products(cells: Sequence[torch.Tensor], weights: Sequence[torch.Tensor]) -> torch.Tensor:
    """``sum_k cells[k] @ weights[k].t()``: ``[N, K]`` from ``cells[k] [N, C_k]`` and
    ``weights[k] [K, C_k]``, summed in place into the first product."""
    out = cells[0] @ weights[0].t()
    for part, weight in zip(cells[1:], weights[1:]):
        # In place: torch.addmm(out, ...) would copy ``out`` into a new result first, a
        # canvas-sized copy for every part after the first. The products' backward needs
        # their inputs only, so autograd lets the sum overwrite them. Autocast casts the
        # first product's operands but no in-place op's, so these take the sum's dtype.
        out.addmm_(part.to(out.dtype), weight.t().to(out.dtype))
    return out


def _product_dtype(cells: torch.Tensor, weight: torch.Tensor) -> torch.dtype:
    """The dtype of ``cells @ weight.t()`` here: autocast's for the device if it is on,
    else the operands' promoted dtype."""
    device = cells.device.type
    if torch.is_autocast_enabled(device):
        return torch.get_autocast_dtype(device)
    return torch.promote_types(cells.dtype, weight.dtype)


@torch.library.custom_op("pillar_od::cell_linear_sum", mutates_args=())
def _cell_linear_sum(cells: list[torch.Tensor], weights: list[torch.Tensor]) -> torch.Tensor:
    """:func:`_sum_of_products` as one operator (operands of one dtype), for compiled graphs."""
    return _sum_of_products(cells, weights)


@_cell_linear_sum.register_fake
def _(cells: list[torch.Tensor], weights: list[torch.Tensor]) -> torch.Tensor:
    return cells[0].new_empty((cells[0].shape[0], weights[0].shape[0]))


def _cell_linear_sum_setup(ctx, inputs, output) -> None:
    cells, weights = inputs
    ctx.save_for_backward(*cells, *weights)
    ctx.parts = len(cells)


def _cell_linear_sum_backward(ctx, grad: torch.Tensor):
    saved = ctx.saved_tensors
    cells, weights = saved[: ctx.parts], saved[ctx.parts :]
    grad_cells = [grad @ weight for weight in weights]
    grad_weights = [grad.t() @ part for part in cells]
    return grad_cells, grad_weights


_cell_linear_sum.register_autograd(_cell_linear_sum_backward, setup_context=_cell_linear_sum_setup)


def patch_upsample(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``conv_transpose2d(x, weight, bias, stride=k)`` for a ``k x k`` kernel at stride ``k``,
    as one matrix product over the input cells and a depth-to-space copy.

    ``x``: ``[B, C_in, h, w]``; ``weight``: ``[C_in, C_out, k, k]`` (``ConvTranspose2d``'s
    layout); ``bias``: ``[C_out]`` or None. Returns ``[B, C_out, h k, w k]`` in channels-last
    memory whatever ``x``'s layout (a view of a ``[B, h k, w k, C_out]`` tensor).

    Kernel equal to stride means the output patches never overlap: input cell ``(i, j)``
    alone makes the ``k x k`` patch at ``(i k, j k)``, ``patch[c, a, b] = sum_d x[d] W[d, c,
    a, b]``. So the layer is ``[B h w, C_in] @ [C_in, k k C_out]`` and a copy that moves each
    cell's ``k x k`` patch to its place. Why not the convolution: cuDNN computes this
    layer's weight gradient with a generic implicit-GEMM kernel (see docs/benchmarks.md for
    the measurement); here it is a matrix product with the cells as the reduction.
    """
    if weight.dim() != 4 or weight.shape[2] != weight.shape[3] or x.dim() != 4 or x.shape[1] != weight.shape[0]:
        raise ValueError(
            f"patch_upsample: x {tuple(x.shape)} and weight {tuple(weight.shape)}; expected x [B, C_in, h, w] "
            "and weight [C_in, C_out, k, k]"
        )
    b, c_in, h, w = x.shape
    c_out, k = weight.shape[1], weight.shape[2]
    cells = x.permute(0, 2, 3, 1).reshape(b * h * w, c_in)
    # Columns ordered (a, b, C_out): each output row of the patch is then C_out-contiguous
    # runs of k cells, which the depth-to-space copy moves as whole rows.
    columns = weight.permute(0, 2, 3, 1).reshape(c_in, k * k * c_out)
    if bias is None:
        patches = cells @ columns
    else:
        patches = torch.addmm(bias.repeat(k * k), cells, columns)
    # [B h, w, a, (b, C_out)] -> [B h, a, w, (b, C_out)]: one transposition of whole rows.
    out = patches.view(b * h, w, k, k * c_out).transpose(1, 2).reshape(b, h * k, w * k, c_out)
    return out.permute(0, 3, 1, 2)


def computes_in_float32_on_cuda(x: torch.Tensor) -> bool:
    """Whether an operation on ``x`` here runs in float32 on a CUDA device: ``x`` is float32
    and no autocast to a lower precision is active for its device."""
    if x.device.type != "cuda":
        return False
    if torch.is_autocast_enabled(x.device.type):
        return torch.get_autocast_dtype(x.device.type) == torch.float32
    return x.dtype == torch.float32


#: Devices where :class:`PatchUpsample` computes by the matrix product; elsewhere it is the
#: convolution. Not CUDA: on an H200 (``tools/bench_layers.py``, 2026-12-24,
#: docs/benchmarks.md) cuDNN's transposed convolution was the faster form in every row,
#: forward and forward + backward, bf16 and float32.
PATCH_PRODUCT_DEVICES = frozenset({"cpu"})


def uses_patch_product(x: torch.Tensor) -> bool:
    """Whether :class:`PatchUpsample` computes ``x``'s upsampling as the matrix product: on
    the devices of :data:`PATCH_PRODUCT_DEVICES`, except in float32 on CUDA, where cuDNN's
    convolution runs in TF32 (torch's default for convolutions, as for every other
    convolution of the model) while a matrix product would run in full float32 (torch's
    default for matrix products)."""
    return x.device.type in PATCH_PRODUCT_DEVICES and not computes_in_float32_on_cuda(x)


class PatchUpsample(nn.ConvTranspose2d):
    """``nn.ConvTranspose2d(in_channels, out_channels, factor, stride=factor)``, the same
    parameters and state dict, computed by :func:`patch_upsample` where
    :func:`uses_patch_product` says so: ``[B, in, H, W] -> [B, out, H factor, W factor]``,
    channels-last."""

    def __init__(self, in_channels: int, out_channels: int, factor: int, bias: bool = True):
        super().__init__(in_channels, out_channels, factor, stride=factor, bias=bias)

    def forward(self, input: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if output_size is not None:
            raise ValueError("PatchUpsample: output_size is fixed by the factor; pass None")
        if not uses_patch_product(input):
            return super().forward(input)
        return patch_upsample(input, self.weight, self.bias)


def set_batch_norm(module: nn.Module, momentum: float, eps: float) -> None:
    """Sets every BatchNorm layer under ``module`` to ``momentum`` (torch's convention:
    running = (1 - momentum) * running + momentum * batch) and ``eps``."""
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.momentum, m.eps = momentum, eps


def init_he_uniform(module: nn.Module) -> None:
    """Keras's ``he_uniform`` (the released code's initialiser) for every convolution,
    transposed convolution and linear layer under ``module``: weights from
    U(+-sqrt(6 / fan_in)), biases zero. Keras counts a transposed convolution's fan-in over
    its output channels times the kernel area, as torch does for ``ConvTranspose2d``."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_uniform_(m.weight, a=0.0, mode="fan_in", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
