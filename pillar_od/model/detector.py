"""PillarOD: the whole detector, from points to per-cell class logits and box regression.

    points [N, 3+F] + frame of each point
      -> crop to the grid's range
      -> decorate (pillar statistics in every view) -> PointNet
      -> per view: embed -> scatter_max into a canvas -> ViewNet -> bilinear gather
      -> concat [views..., point-wise branch] -> fusion MLP -> scatter_max into the BEV canvas
         (on CUDA the fusion's first linear layer acts on each view's canvas before the
         gather, which is linear: the same function, a third of the gathered channels)
      -> PointPillars backbone -> the head of ``config.head.type`` (:mod:`pillar_od.task`)

All canvases are channels-last (see :mod:`pillar_od.model.pointnet`). The geometry (crop,
projection, decoration) runs in float32 whatever the autocast dtype; the networks follow
autocast.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple, cast

import torch
from torch import nn

from ..config import ModelConfig
from ..profiling import NULL_TIMER
from ..task.base import HeadInputs
from .backbone import PillarBackbone
from .decoration import PointDecoration
from .layers import PointMLP, init_he_uniform, set_batch_norm
from .pointnet import CanvasMax, gather_from_canvas, scatter_to_canvas
from .view_net import ViewNet
from .views import BevView, Grid, Projection, View, build_views


def check_point_chunk(point_chunk: int | None) -> int | None:
    """``point_chunk`` itself when it is None or a positive int; raises ValueError otherwise."""
    if point_chunk is not None and (
        isinstance(point_chunk, bool) or not isinstance(point_chunk, int) or point_chunk < 1
    ):
        raise ValueError(f"point_chunk must be a positive int or None, got {point_chunk!r}")
    return point_chunk


def check_point_batch_values(point_batch: torch.Tensor, batch_size: int) -> None:
    """Raises unless every value of ``point_batch`` lies in ``[0, batch_size)``. On the CPU
    only: on CUDA the check would read back to the host every step (a stall of the whole
    pipeline, and no CUDA graph could hold the frame); there the loaders' collate builds
    point_batch in range."""
    if (
        point_batch.device.type == "cpu"
        and point_batch.numel()
        and not torch.compiler.is_compiling()
        and not (int(point_batch.min()) >= 0 and int(point_batch.max()) < batch_size)
    ):
        raise ValueError(
            f"point_batch values must be in [0, batch_size={batch_size}), got [{int(point_batch.min())}, {int(point_batch.max())}]"
        )


def _only(projection: Projection, keep: torch.Tensor | None) -> Projection:
    """``projection`` with the points outside ``keep [N]`` (bool) moved off the grid (cell
    -1: no pillar, no statistics, zero gathered features); ``keep=None``: unchanged."""
    if keep is None:
        return projection
    return replace(projection, cell=torch.where(keep, projection.cell, -1))


class DecorationStage(NamedTuple):
    """What :meth:`PillarOD.decoration_stage` hands the rest of the forward.

    Attributes:
        points: ``[N', 3 + F]`` float32, the kept points (all rows in the static frame).
        point_batch: ``[N']`` int64 frame of each.
        keep: ``[N']`` bool rows that take part (static frame); None after the crop.
        projections: each view's :class:`Projection` of the points (rows outside ``keep``
            off every grid).
        bev: the points' projection onto the backbone's canvas.
        decorated: ``[N', width]`` float32 PointNet input.
    """

    points: torch.Tensor
    point_batch: torch.Tensor
    keep: torch.Tensor | None
    projections: list[Projection]
    bev: Projection
    decorated: torch.Tensor


def union_of_intervals(intervals) -> list[tuple[float, float]]:
    """The half-open intervals ``[low, high)`` as the fewest disjoint ones covering the same
    values: sorted, empty ones dropped, overlapping or touching ones merged."""
    merged: list[tuple[float, float]] = []
    for low, high in sorted((float(a), float(b)) for a, b in intervals if a < b):
        if merged and low <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], high))
        else:
            merged.append((low, high))
    return merged


def output_grid(config: ModelConfig) -> Grid:
    """The grid of the heads' output: the backbone's BEV canvas downsampled by
    ``config.output_stride`` (targets are assigned on it)."""
    return BevView(config.grid, limit_z=False).grid.downsample(config.output_stride)


class PointRange:
    """The detector's crop: ``PointRange(...)(points)`` is ``[N]`` bool for ``points [N, 3 +
    F]``, True where the point lies over the BEV grid and within the z range of at least one
    view (``grid.z_range`` when no view is used); each view then sees only the points of its
    own range, and the backbone's canvas all kept points.

    :meth:`of` builds it from a model config alone, which is how the training loader's
    workers crop a batch before the forward (:class:`pillar_od.training.TrainingCollate`);
    :class:`PillarOD` holds one over its own views. Float32 throughout, and only subtractions,
    products and comparisons (:meth:`Grid.cell_coordinates`), which round the same on every
    device: the CPU's crop keeps the points the GPU's would."""

    def __init__(self, views: list[View], canvas: BevView, z_range: tuple[float, float]):
        self.views, self.canvas, self.z_range = views, canvas, z_range

    @classmethod
    def of(cls, config: ModelConfig) -> PointRange:
        return cls(build_views(config), BevView(config.grid, limit_z=False), config.grid.z_range)

    def __call__(self, points: torch.Tensor, canvas: Projection | None = None) -> torch.Tensor:
        """``canvas``: the points' projection onto the backbone's canvas, when the caller has
        it already."""
        ranges = [view.z_range for view in self.views] or [self.z_range]
        keep = (canvas if canvas is not None else self.canvas.project(points[:, :3])).valid
        bounds = [r for r in ranges if r is not None]
        if len(bounds) < len(ranges):
            return keep
        z = points[:, 2]
        in_z = None
        # Views of one z range (the default BEV and cylindrical) test it once.
        for z0, z1 in union_of_intervals(bounds):
            inside = (z >= z0) & (z < z1)
            in_z = inside if in_z is None else in_z | inside
        return keep & in_z if in_z is not None else torch.zeros_like(keep)


class PillarOD(nn.Module):
    """The detector of Wang et al. (ECCV 2020), configured by :class:`ModelConfig`."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.views = build_views(config)
        self.bev = BevView(config.grid, limit_z=False)  # the backbone's canvas, whether or not "bev" is a view
        self.output_grid = output_grid(config)
        self.point_range = PointRange(self.views, self.bev, config.grid.z_range)
        self.channels_last = True

        self.decoration = PointDecoration(config)
        width = self.decoration.width
        self.pointnet = PointMLP(width, config.pointnet_channels)
        self.view_embeddings = nn.ModuleDict(
            {v.name: PointMLP(config.pointnet_channels, config.view_net.embed_channels) for v in self.views}
        )
        view_nets = {v.name: ViewNet(config.view_net.embed_channels, config.view_net, v.sections) for v in self.views}
        self.view_nets = nn.ModuleDict(view_nets)
        pointwise_in = width if config.pointwise_input == "decorated" else config.pointnet_channels
        self.pointwise = PointMLP(pointwise_in, config.pointwise_channels)
        fused = sum(net.out_channels for net in view_nets.values()) + config.pointwise_channels
        self.fusion = PointMLP(fused, config.fusion_channels)
        # Each view's columns of the fusion's first linear layer, then the point-wise branch's.
        starts = [0]
        for view in self.views:
            starts.append(starts[-1] + view_nets[view.name].out_channels)
        self._fusion_columns = {v.name: (starts[i], starts[i + 1]) for i, v in enumerate(self.views)}
        self._pointwise_column = starts[-1]
        #: Apply the fusion's first linear layer to each view's CNN output before the gather
        #: (see :meth:`_fuses_before_gather`); None: on CUDA only.
        self.fuse_before_gather: bool | None = None
        self.backbone = PillarBackbone(config.fusion_channels, config.backbone)
        # Imported here: the task package builds on the model's layers and views.
        from ..task import build_head

        self.heads = build_head(config, self.backbone.out_channels)
        if config.init == "he_uniform":
            for name, child in self.named_children():
                if name != "heads":  # the heads keep their own initialisation
                    init_he_uniform(child)
        set_batch_norm(self, config.bn_momentum, config.bn_eps)

    def compile_dense(self, **options) -> PillarOD:
        """Compiles the dense networks (view CNNs, backbone, heads) in place with
        ``torch.compile`` (``options`` pass through, e.g. ``mode``); returns ``self``.

        Their inputs are canvases of fixed shape, so each compiles once per batch size, and in
        training the backward of their BN + ReLU chains fuses too. The point-wise stages stay
        eager (their sizes change with every frame, and their work is mostly our own
        kernels), except the per-point MLPs if :meth:`compile_point_mlps` compiles them.
        ``Module.compile`` keeps the parameter names, so state dicts, the EMA and
        checkpoints are the same as without it.

        Static shapes (``dynamic=False``; ``dynamic=True`` is refused). The view CNNs share one
        ``forward``, so otherwise the second view's canvas would make torch.compile recompile
        that code with symbolic sizes (automatic dynamic shapes) for a shape that never
        changes; and with symbolic sizes Inductor (torch 2.13) fails to order the strides of
        :class:`~pillar_od.model.layers.PatchUpsample`'s output after a stride-2 stage.
        """
        if options.get("dynamic"):
            raise ValueError("compile_dense: dynamic=True; the dense networks compile for static shapes only")
        options["dynamic"] = False
        for net in self.view_nets.values():
            net.compile(**options)
        self.backbone.compile(**options)
        self.heads.compile(**options)
        return self

    def point_mlps(self) -> list[PointMLP]:
        """The per-point MLPs: the PointNet, each view's embedding, the point-wise branch and
        the fusion."""
        return [self.pointnet, *(cast(PointMLP, m) for m in self.view_embeddings.values()), self.pointwise, self.fusion]

    def compile_point_mlps(self) -> PillarOD:
        """Compiles the per-point MLPs (:meth:`point_mlps`) in place with ``torch.compile``
        for dynamic point counts; returns ``self``.

        Each is Linear, BatchNorm1d and ReLU over ``[N, C]`` with N new in every frame. On
        CUDA their training batch norm and ReLU are one op already
        (:func:`pillar_ext.batch_norm_relu`, which the compiled graph keeps whole), so this
        compiles little more than the products; on the CPU, torch's batch norm and the ReLU
        are fused by Inductor instead.

        Always torch.compile's default mode, never CUDA graphs (``reduce-overhead``): a graph
        is recorded per input shape, and the point count changes every step. Parameter names
        are kept, as with :meth:`compile_dense`."""
        for mlp in self.point_mlps():
            mlp.compile(dynamic=True)
        return self

    def in_range(self, points: torch.Tensor, canvas: Projection | None = None) -> torch.Tensor:
        """``[N]`` bool: the points the forward keeps (:class:`PointRange`)."""
        return self.point_range(points, canvas)

    def forward(
        self,
        points: torch.Tensor,
        point_batch: torch.Tensor,
        batch_size: int,
        timer=NULL_TIMER,
        point_chunk: int | None = None,
        point_mask: torch.Tensor | None = None,
        points_in_range: bool = False,
    ):
        """Runs the detector on a batch; returns the head's output (for the pillar head a
        :class:`pillar_od.task.pillar.PillarOutput`), which :mod:`pillar_od.task` turns into
        a loss or detections.

        Args:
            points: ``[N, 3 + F]`` x, y, z (metres, vehicle frame) and F sensor features.
            point_batch: ``[N]`` int64 frame of each point in ``[0, batch_size)``.
            batch_size: number of frames B.
            timer: a :class:`pillar_od.profiling.StageTimer` for per-stage timing.
            point_chunk: when the kept points outnumber it, run the point-wise stages
                (decoration, point MLPs, gathers) on at most this many points at a time, so
                that memory grows with the canvases rather than with the points; the output
                is the same up to float rounding in the MLPs (see :meth:`_forward_chunked`).
                Evaluation mode without gradients only; None runs all points at once.
            point_mask: ``[N]`` bool, the static-shape forward (evaluation mode): every row
                stays in place, those that are False here or out of range are ignored (no
                pillar, no statistics, no gather, no candidate), and no shape depends on
                the data, so the forward can be captured in a CUDA graph
                (:class:`pillar_od.inference.Detector` with ``capacity``). The output
                equals the cropped forward's up to float rounding in the MLPs.
            points_in_range: every point is one the crop keeps (:meth:`in_range`) already,
                so the forward skips the crop and its read-back of the kept count (the
                training loader's workers crop each batch so:
                :class:`pillar_od.training.TrainingCollate`). Nothing checks it: a point out
                of range would stay, off the grid of the views it misses but in the point
                MLPs' statistics.
        """
        f = self.config.point_features
        if points.dim() != 2 or points.shape[1] != 3 + f:
            raise ValueError(f"points must be [N, {3 + f}] (x, y, z and {f} features), got {tuple(points.shape)}")
        if point_batch.shape != (points.shape[0],):
            raise ValueError(f"point_batch must be [{points.shape[0]}], got {tuple(point_batch.shape)}")
        check_point_batch_values(point_batch, batch_size)
        chunk = check_point_chunk(point_chunk)
        if point_mask is not None:
            self._check_point_mask(point_mask, points, chunk)
            if points_in_range:
                raise ValueError("point_mask and points_in_range exclude each other: the mask marks the kept rows")
        elif chunk is not None and points.shape[0] > chunk:
            return self._forward_chunked(points, point_batch, batch_size, timer, chunk)
        cl = self.channels_last

        with timer.section("decoration"):
            points, point_batch, keep, projections, bev, decorated = self.decoration_stage(
                points, point_batch, batch_size, point_mask, points_in_range
            )

        with timer.section("point_mlps"):
            # The PointNet and the point-wise branch both take the decorated points: padded
            # and cast for their products once.
            decorated = self.pointnet.product_input(decorated)
            x = self.pointnet(decorated)
            embeddings = [self.view_embeddings[view.name](x) for view in self.views]

        gathered, early = [], self._fuses_before_gather(decorated)
        for view, projection, embedding in zip(self.views, projections, embeddings):
            with timer.section("scatter"):
                pillar = projection.pillar_index(point_batch, view.grid)
                canvas = scatter_to_canvas(embedding, pillar, batch_size, view.grid, cl)
            with timer.section("view_cnns"):
                features = self._view_features(view, canvas, early)
            with timer.section("gather"):
                gathered.append(self._gather(features, projection, point_batch))

        with timer.section("point_mlps"):
            fused = self._fuse(decorated, x, gathered, early)
        with timer.section("scatter"):
            canvas = scatter_to_canvas(
                fused, bev.pillar_index(point_batch, self.bev.grid), batch_size, self.bev.grid, cl
            )
        with timer.section("backbone"):
            features = self.backbone(canvas)
        with timer.section("heads"):
            return self.heads(features, HeadInputs(self.output_grid, points[:, :3], point_batch, batch_size, keep))

    def decoration_stage(
        self,
        points: torch.Tensor,
        point_batch: torch.Tensor,
        batch_size: int,
        point_mask: torch.Tensor | None = None,
        points_in_range: bool = False,
    ) -> DecorationStage:
        """The forward's first stage, in float32 whatever the autocast: the crop to the range
        (``point_mask=None``, one read-back; none either with ``points_in_range``) or, for
        the static frame, the range mask beside ``point_mask``; every view's projection; the
        decorated points. Arguments as in :meth:`forward` (not checked again here)."""
        with torch.autocast(points.device.type, enabled=False):
            points = points.float()
            # Every point's cell of the backbone's canvas, made once: the crop, the canvas
            # and the BEV view (the same grid, limited in z) all use it.
            on_canvas = self.bev.project(points[:, :3])
            keep = None
            if point_mask is None and not points_in_range:
                kept = torch.nonzero(self.in_range(points, on_canvas)).squeeze(1)  # one read-back for all three
                points, point_batch = points[kept], point_batch[kept]
                on_canvas = Projection(coords=on_canvas.coords[kept], cell=on_canvas.cell[kept])
            elif point_mask is not None:
                keep = point_mask & self.in_range(points, on_canvas)
            projections, bev, named = self._project(points[:, :3], keep, on_canvas)
            decorated = self.decoration(points, point_batch, batch_size, named)
        return DecorationStage(points, point_batch, keep, projections, bev, decorated)

    def _project(
        self, xyz: torch.Tensor, keep: torch.Tensor | None = None, canvas: Projection | None = None
    ) -> tuple[list[Projection], Projection, dict[str, Projection]]:
        """Points ``xyz [N, 3]`` in every view: ``(the views' projections, the backbone
        canvas's, the projections by name for the decoration)``; with ``keep [N]`` (bool,
        the static-shape forward) the other points are off every grid. ``canvas``: the
        points' projection onto the backbone's canvas, if made already."""
        if canvas is None:
            canvas = self.bev.project(xyz)
        projections = [_only(self._project_view(view, xyz, canvas), keep) for view in self.views]
        bev = _only(canvas, keep)
        named = {"bev": bev, **{v.name: p for v, p in zip(self.views, projections)}}
        if keep is not None:
            # The decoration projects the views it lacks itself: hand it masked ones.
            named.update({v.name: _only(v.project(xyz), keep) for v in self.decoration.views if v.name not in named})
        return projections, bev, named

    def _project_view(self, view: View, xyz: torch.Tensor, canvas: Projection) -> Projection:
        """One view's projection; the BEV view on the canvas's grid reuses the canvas's."""
        if isinstance(view, BevView) and view.grid == self.bev.grid:
            return view.project(xyz, unlimited=canvas)
        return view.project(xyz)

    def _gather(self, features: torch.Tensor, projection: Projection, point_batch: torch.Tensor) -> torch.Tensor:
        """``[N, C]`` a view's canvas ``features [B, C, H, W]`` at its points (zero off the grid)."""
        return gather_from_canvas(
            features, projection.gather_coords, point_batch, projection.valid, self.config.interpolation
        )

    @property
    def _fusion_input_layer(self) -> nn.Linear:
        """The fusion MLP's first layer (a Linear of its concatenated inputs)."""
        return cast(nn.Linear, self.fusion[0])

    def _fuses_before_gather(self, like: torch.Tensor) -> bool:
        """Whether the fusion's first (linear) layer acts on each view's CNN output before the
        gather (:meth:`_view_features`) rather than on the gathered features, for tensors on
        ``like``'s device: :attr:`fuse_before_gather`, or by default on CUDA only.

        The gather interpolates linearly, so ``W @ gather(F) == gather(W F)`` up to float
        rounding. On a GPU applying the layer first moves ``fusion_channels`` (128) values
        per tap instead of the view's 384, forward and in the backward's atomics, for a
        matrix product over the canvas's cells that the tensor cores run in a small fraction
        of the frame. On a CPU that product's FLOPs cost more than the traffic saved: a
        canvas has several times as many cells as a frame has points."""
        return like.is_cuda if self.fuse_before_gather is None else self.fuse_before_gather

    def _view_features(self, view: View, canvas: torch.Tensor, early: bool) -> torch.Tensor:
        """``view``'s CNN on its ``canvas [B, C, H, W]``: its features, or with ``early``
        (:meth:`_fuses_before_gather`) ``[B, fusion_channels, H, W]``, those features
        through the view's columns of the fusion's first linear layer at every cell."""
        net = self.view_nets[view.name]
        if not early:
            return net(canvas)
        start, end = self._fusion_columns[view.name]
        weight = self._fusion_input_layer.weight
        if not torch.is_grad_enabled():
            # A slice of a parameter made under no_grad claims requires_grad with no grad
            # function; module hooks that look for one (ModuleTracker, so FlopCounterMode)
            # raise on such an argument. A slice of the detached weight is a plain tensor.
            weight = weight.detach()
        return net(canvas, weight[:, start:end])

    def _fuse(
        self, decorated: torch.Tensor, x: torch.Tensor, gathered: list[torch.Tensor], projected: bool
    ) -> torch.Tensor:
        """``[N, fusion_channels]`` the fusion MLP over the gathered view features and the
        point-wise branch (of the decorated points or the PointNet output ``x``).
        ``projected``: the gathered features are of the views' :meth:`_view_features` with
        ``early``, so they carry the first layer's product already and are summed with the
        point-wise branch's share instead of concatenated."""
        pointwise = self.pointwise(decorated if self.config.pointwise_input == "decorated" else x)
        if not projected:
            return self.fusion(torch.cat(gathered + [pointwise], dim=1))
        first = self._fusion_input_layer
        weight = first.weight[:, self._pointwise_column :]
        if not gathered:
            return self.fusion.after_first_linear(nn.functional.linear(pointwise, weight, first.bias))
        # The views' shares summed, then the point-wise share's product added to them in the
        # matrix product's epilogue (addmm): one [N, C] pass fewer than adding each share to
        # the product (0.3 ms a pass at batch 8 on an H100, 2026-12-25).
        views = gathered[0]
        for view_part in gathered[1:]:
            views = views + view_part
        if first.bias is not None:
            views = views + first.bias
        return self.fusion.after_first_linear(torch.addmm(views, pointwise, weight.t()))

    def _check_point_mask(self, point_mask: torch.Tensor, points: torch.Tensor, chunk: int | None) -> None:
        if point_mask.shape != (points.shape[0],) or point_mask.dtype != torch.bool:
            raise ValueError(
                f"point_mask must be a [{points.shape[0]}] bool tensor, got {tuple(point_mask.shape)} {point_mask.dtype}"
            )
        if self.training:
            raise ValueError(
                "point_mask: the static-shape forward needs evaluation mode (model.eval()); in "
                "training mode batch norm would pool the padding rows too"
            )
        if chunk is not None and points.shape[0] > chunk:
            raise ValueError(f"point_mask and point_chunk={chunk} exclude each other: {points.shape[0]} rows")

    def _forward_chunked(self, points, point_batch, batch_size, timer, chunk: int):
        """:meth:`forward` with the point-wise stages in chunks of ``chunk`` points.

        In evaluation mode every point-wise stage is a function of its point alone (batch
        norm uses its running statistics), and the two point -> pillar steps need every
        point of a pillar only through a maximum and the decoration's statistics. So:

        1. the decoration's pillar statistics over the whole cloud, as per-pillar tables
           (:meth:`PointDecoration.pillar_tables`);
        2. per chunk: decorate, PointNet, view embeddings, max-merged into each view's
           canvas (:class:`CanvasMax`); then the view CNNs on the full canvases;
        3. per chunk again (the PointNet is recomputed rather than kept for every point):
           gather the view features, point-wise branch, fusion, max-merged into the BEV
           canvas; then the backbone and the head on the full canvas.

        Decoration, scatters and gathers are exact; the MLPs may round differently for a
        different number of rows (the matrix kernels block by size), ~1e-7 relative.
        """
        if self.training:
            raise ValueError(
                "point_chunk: the chunked forward needs evaluation mode (model.eval()); in "
                "training mode batch norm pools over all points at once"
            )
        if torch.is_grad_enabled():
            raise ValueError(
                "point_chunk: the chunked forward computes no gradients; call it under "
                "torch.no_grad() or torch.inference_mode()"
            )
        cl = self.channels_last
        device = points.device.type
        with timer.section("decoration"), torch.autocast(device, enabled=False):
            points = points.float()
            keep = self.in_range(points)
            if not bool(keep.all()):  # a prepared cloud (Detector) is cropped already: no copy
                points, point_batch = points[keep], point_batch[keep]
            tables = self.decoration.pillar_tables(points, point_batch, batch_size)
        n = points.shape[0]

        def point_features(start: int):
            """One chunk's frames, view projections, BEV projection, decoration and PointNet output."""
            with timer.section("decoration"), torch.autocast(device, enabled=False):
                rows, rows_batch = points[start : start + chunk], point_batch[start : start + chunk]
                projections, bev, named = self._project(rows[:, :3])
                decorated = self.decoration(rows, rows_batch, batch_size, named, tables=tables)
            with timer.section("point_mlps"):
                return rows_batch, projections, bev, decorated, self.pointnet(decorated)

        early = self._fuses_before_gather(points)
        view_canvases = [CanvasMax(batch_size, view.grid, cl) for view in self.views]
        for start in range(0, n, chunk):
            rows_batch, projections, _, _, x = point_features(start)
            for view, projection, canvas in zip(self.views, projections, view_canvases):
                with timer.section("point_mlps"):
                    embedding = self.view_embeddings[view.name](x)
                with timer.section("scatter"):
                    canvas.add(embedding, projection.pillar_index(rows_batch, view.grid))
        view_features = []
        for view, canvas in zip(self.views, view_canvases):
            with timer.section("view_cnns"):
                # Through the fusion's first layer once for all chunks (see _fuses_before_gather).
                view_features.append(self._view_features(view, canvas.canvas(), early))
        del view_canvases

        bev_canvas = CanvasMax(batch_size, self.bev.grid, cl)
        for start in range(0, n, chunk):
            rows_batch, projections, bev, decorated, x = point_features(start)
            with timer.section("gather"):
                gathered = [
                    self._gather(features, projection, rows_batch)
                    for projection, features in zip(projections, view_features)
                ]
            with timer.section("point_mlps"):
                fused = self._fuse(decorated, x, gathered, early)
            with timer.section("scatter"):
                bev_canvas.add(fused, bev.pillar_index(rows_batch, self.bev.grid))
        del view_features
        with timer.section("backbone"):
            features = self.backbone(bev_canvas.canvas())
        with timer.section("heads"):
            return self.heads(features, HeadInputs(self.output_grid, points[:, :3], point_batch, batch_size))
