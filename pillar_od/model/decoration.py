"""Point decoration: the per-point input features of the PointNet.

Each point keeps its raw values (x, y, z and the sensor features) and gains, for every
decorating view (``DecorationConfig.views``, by default the model's views), statistics of
the pillar it falls in. The pillar statistics (count, mean, covariance about the mean) come
from one fused op per view, :func:`pillar_ext.pillar_statistics` (its pure-torch reference
runs where the compiled library is missing); the centre offsets are a few elementwise ops.
Everything runs in float32 and is not differentiable (points are data).

Feature layouts (``DecorationConfig.layout``), per decorating view, in this order:

``"compact"`` (ours), each item as enabled by its flag:
    - centre offset (2): the point minus its pillar's centre, in metres (the cylindrical
      view's azimuth offset as arc length at the point's range); ``center_offsets``
    - mean offset (3): x, y, z minus the mean of its pillar's points; ``mean_offsets``
    - log(1 + n) (1), n the pillar's point count; ``point_count``
    - covariance (6): xx, yy, zz, xy, xz, yz of its pillar's x, y, z about their mean
      (divided by n); ``covariance``
    The statistics are of x, y, z in every view. 29 features with both views and 2 sensor
    features.

``"release"`` (the authors' released code, 46 features with both views): statistics of the
view's own frame coordinates q, x, y, z for BEV and (azimuth [rad], z, range) for the
cylindrical view:
    - q (3), cylindrical view only (BEV's q is x, y, z, already in the raw point)
    - q minus the centre of its voxel (3): the pillar centre for the two gridded axes; the
      middle of the model's range for the third (BEV: ``grid.z_range``; cylindrical: range
      [0, the BEV grid's farthest corner], the release's [0, 107 m]). A constant shift of
      an input feature is removed by the BatchNorm after the PointNet's first (bias-free)
      layer, so the choice of that middle does not change what the model can learn.
    - n (1), the raw point count
    - q minus the pillar mean (3)
    - the full 3 x 3 covariance of q about the mean, row-major (9; the release keeps the
      three repeated off-diagonal entries)
    - the pillar mean of q (3)
    The release gathers voxel 0's statistics for points outside the grid; ours are zeros.

Points outside a view's grid get zeros for that view's statistics and offsets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

import pillar_ext
from pillar_ext.ops import pillar_statistics as stats_columns

from ..config import DecorationConfig, ModelConfig
from ..devices import constant_like, device_constant
from .views import BevView, CylindricalView, Projection, build_view

# Columns of pillar_statistics' [N, 13] output that each layout keeps, in its order.
_RELEASE_COLUMNS = (
    [stats_columns.COUNT.start]
    + list(range(stats_columns.OFFSET.start, stats_columns.OFFSET.stop))
    # xx, yy, zz, xy, xz, yz (4..9) -> row-major xx xy xz / xy yy yz / xz yz zz
    + [4, 7, 8, 7, 5, 9, 8, 9, 6]
    + list(range(stats_columns.MEAN.start, stats_columns.MEAN.stop))
)


def decoration_views(config: ModelConfig) -> tuple[str, ...]:
    """Names of the views whose pillars decorate the points."""
    views = config.decoration.views
    return tuple(config.views if views is None else views)


def _compact_columns(config: DecorationConfig) -> list[int]:
    columns = []
    if config.mean_offsets:
        columns += list(range(stats_columns.OFFSET.start, stats_columns.OFFSET.stop))
    if config.point_count:
        columns.append(stats_columns.COUNT.start)
    if config.covariance:
        columns += list(range(stats_columns.COVARIANCE.start, stats_columns.COVARIANCE.stop))
    return columns


def view_decoration_width(view: str, config: DecorationConfig) -> int:
    """Number of features one decorating view adds."""
    if config.layout == "release":
        return (0 if view == "bev" else 3) + 3 + len(_RELEASE_COLUMNS)
    return 2 * config.center_offsets + len(_compact_columns(config))


def decoration_width(config: ModelConfig) -> int:
    """Number of decorated features per point: x, y, z, the sensor features and every
    decorating view's features."""
    per_view = sum(view_decoration_width(v, config.decoration) for v in decoration_views(config))
    return 3 + config.point_features + per_view


class PointDecoration:
    """Decorates the points of a batch for the PointNet (see the module docstring).

    ``PointDecoration(model_config)(points, point_batch, batch_size, projections)`` returns
    ``[N, width]`` float32 features of ``points [N, 3 + F]``; ``point_batch [N]`` int64
    gives each point's frame in a batch of ``batch_size``; ``projections`` maps view names
    to the projections the model already made (any decorating view missing from it is
    projected here).

    A cloud too large to decorate at once is decorated in chunks of points: the pillar
    statistics need every point of a pillar, so :meth:`pillar_tables` first computes them
    per pillar over the whole cloud, and each chunk's call then reads them from those
    tables (``tables=``) instead of running the op; the features are the same, bit for bit.
    """

    def __init__(self, config: ModelConfig):
        self.config = config.decoration
        self.views = [build_view(name, config) for name in decoration_views(config)]
        self.width = decoration_width(config)
        x0, x1 = config.grid.x_range
        y0, y1 = config.grid.y_range
        self._bev_z_middle = 0.5 * sum(config.grid.z_range)
        self._cyv_range_middle = 0.5 * math.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))
        self._compact_columns = _compact_columns(self.config)

    @staticmethod
    def _select(stats: torch.Tensor, columns: list[int]) -> torch.Tensor:
        """``stats[:, columns]`` with the index tensor made once per device (indexing with a
        Python list would copy it to the device on every call)."""
        return stats.index_select(1, device_constant(columns, torch.int64, stats.device))

    def __call__(
        self,
        points: torch.Tensor,
        point_batch: torch.Tensor,
        batch_size: int,
        projections: Mapping[str, Projection] | None = None,
        tables: Mapping[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``tables``: the :meth:`pillar_tables` of the whole cloud these points are a chunk
        of; None computes the statistics over ``points`` themselves."""
        points = points.float()
        xyz = points[:, :3]
        projections = projections or {}
        features = [points]
        for view in self.views:
            projection = projections.get(view.name)
            if projection is None:
                projection = view.project(xyz)
            table = None if tables is None else tables.get(view.name)
            if self.config.layout == "release":
                features += self._release_features(view, xyz, point_batch, batch_size, projection, table)
            else:
                features += self._compact_features(view, xyz, point_batch, batch_size, projection, table)
        return torch.cat(features, dim=1)

    @torch.no_grad()
    def pillar_tables(
        self, points: torch.Tensor, point_batch: torch.Tensor, batch_size: int
    ) -> dict[str, torch.Tensor]:
        """Per decorating view, ``[B * H * W + 1, 13]`` float32: the statistics of each pillar
        of the whole cloud ``points [N, 3 + F]`` in :func:`pillar_ext.pillar_statistics`'
        columns (count not logged), the last row zeros (points outside the view). Only the
        pillar columns (count, covariance, mean) are meaningful: the offset is per point.

        The op's per-point rows are written to their pillars' rows (every point of a pillar
        carries the same pillar columns), so the tables hold exactly what the op computed;
        its ``[N, 13]`` output lives for one view at a time."""
        xyz = points.float()[:, :3]
        tables = {}
        for view in self.views:
            projection = view.project(xyz)
            coords = xyz if self.config.layout == "compact" else self._release_frame(view, xyz)
            if self.config.layout == "compact" and not self._compact_columns:
                continue  # centre offsets only: no statistics to look up
            stats = self._statistics(coords, view, point_batch, batch_size, projection, log_count=False)
            num_pillars = batch_size * view.grid.num_cells
            row = _table_rows(projection.pillar_index(point_batch, view.grid), num_pillars)
            tables[view.name] = stats.new_zeros((num_pillars + 1, stats.shape[1])).index_copy_(0, row, stats)
            del stats
        return tables

    def _statistics(self, coords, view, point_batch, batch_size, projection, log_count, table=None):
        pillar = projection.pillar_index(point_batch, view.grid)
        num_pillars = batch_size * view.grid.num_cells
        if table is not None:
            # A chunk of a larger cloud: the pillar's columns from the whole cloud's table,
            # the offset p - mu (and the zero row outside the view) as the op computes them.
            stats = table.index_select(0, _table_rows(pillar, num_pillars))
            if log_count:
                stats[:, stats_columns.COUNT] = torch.log1p(stats[:, stats_columns.COUNT])
            valid = projection.valid[:, None].to(coords.dtype)
            stats[:, stats_columns.OFFSET] = (coords - stats[:, stats_columns.MEAN]) * valid
            return stats
        # The indices come from the projection, in range by construction: no host read.
        return pillar_ext.pillar_statistics(coords, pillar, num_pillars, log_count=log_count, check_index=False)

    def _compact_features(self, view, xyz, point_batch, batch_size, projection, table=None) -> list[torch.Tensor]:
        out = []
        if self.config.center_offsets:
            out.append(view.center_offsets(xyz, projection.coords) * projection.valid[:, None])
        columns = self._compact_columns
        if columns:
            stats = self._statistics(xyz, view, point_batch, batch_size, projection, log_count=False, table=table)
            # log(1 + count) through torch, not the kernel's libm: the same function on every
            # device and bitwise the features of the torch chain the op replaced.
            count = stats_columns.COUNT.start
            stats[:, count] = torch.log1p(stats[:, count])
            # Today's full set is the contiguous columns 0..9: a view, no copy.
            contiguous = columns == list(range(columns[0], columns[0] + len(columns)))
            out.append(stats[:, columns[0] : columns[0] + len(columns)] if contiguous else self._select(stats, columns))
        return out

    def _release_frame(self, view, xyz) -> torch.Tensor:
        """``[N, 3]`` the view's own frame coordinates q whose statistics the release keeps:
        x, y, z for BEV, (azimuth [rad], z, range [m]) for the cylindrical view."""
        if isinstance(view, BevView):
            return xyz
        if isinstance(view, CylindricalView):
            rho = torch.linalg.vector_norm(xyz[:, :2], dim=1, keepdim=True)
            return torch.cat([view.view_coordinates(xyz), rho], dim=1)
        raise ValueError(f"decoration layout 'release' has no frame for view {view.name!r}")

    def _release_features(self, view, xyz, point_batch, batch_size, projection, table=None) -> list[torch.Tensor]:
        valid = projection.valid[:, None]
        grid = view.grid
        cell = constant_like(grid.cell, xyz)
        # Gridded axes: q - centre = (coords - (floor(coords) + 0.5)) * cell size.
        grid_offset = (projection.coords - view.cell_center_coords(projection.coords)) * cell
        frame = self._release_frame(view, xyz)
        out = []
        if isinstance(view, BevView):
            third = xyz[:, 2:3] - self._bev_z_middle
        else:
            third = frame[:, 2:3] - self._cyv_range_middle
            out.append(frame)
        out.append(torch.cat([grid_offset, third], dim=1) * valid)
        stats = self._statistics(frame, view, point_batch, batch_size, projection, log_count=False, table=table)
        out.append(self._select(stats, _RELEASE_COLUMNS))
        return out


def _table_rows(pillar: torch.Tensor, num_pillars: int) -> torch.Tensor:
    """``[N]`` int64 row of each point in a pillar table: its pillar, the last row
    (``num_pillars``, zeros) for a point outside the view."""
    return torch.where(pillar >= 0, pillar, num_pillars)
