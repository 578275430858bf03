"""Views: how points map to the cells of a 2D pillar grid.

A :class:`View` turns x, y, z (metres, vehicle frame) into continuous cell coordinates of
its :class:`Grid`, column first, with the grid convention of ``docs/conventions.md``: cell
(row r, column c) covers [c, c+1) x [r, r+1) in cell units and holds its feature at
(c + 0.5, r + 0.5). The
same coordinates drive the scatter (``floor``), the gather (bilinear at the continuous
position) and target assignment (cell centres), so the three can never disagree by half a
cell (a flaw of the released code).

Views: :class:`BevView` (x, y), :class:`CylindricalView` (azimuth, z), :class:`SphericalView`
(azimuth, inclination about the sensor; MVF's view, for the paper's Table 5) and
:class:`XzView` (x, z, with separate pillars for y >= 0 and y < 0). A new view is one
subclass implementing :meth:`View.view_coordinates` and :meth:`View.center_offsets`, plus
an entry in :func:`build_views` and a grid shape in ``ModelConfig.view_shapes``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

from ..config import BevGridConfig, CylindricalGridConfig, ModelConfig, SphericalGridConfig, XzGridConfig
from ..devices import constant_like, device_constant


@dataclass(frozen=True)
class Grid:
    """A regular 2D grid over some view coordinates (u, v), u along columns, v along rows.

    Attributes:
        origin: (u_min, v_min), the corner of cell (0, 0), in the view's units.
        cell: (du, dv), the cell size in the view's units.
        shape: (H, W) = (rows, columns).
    """

    origin: tuple[float, float]
    cell: tuple[float, float]
    shape: tuple[int, int]

    @property
    def num_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def cells_per_unit(self) -> tuple[float, float]:
        """(1 / du, 1 / dv): cells per unit of u and of v."""
        return 1.0 / self.cell[0], 1.0 / self.cell[1]

    def cell_coordinates(self, uv: torch.Tensor) -> torch.Tensor:
        """``[N, 2]`` continuous cell coordinates (column, row) of ``uv [N, 2]``: cell
        ``(c, r)`` spans ``[c, c + 1) x [r, r + 1)``, its centre at ``(c + 0.5, r + 0.5)``.

        By multiplication with :attr:`cells_per_unit`, not division by the cell size: a
        subtraction and a product round the same way in every kernel (eager CPU and CUDA,
        Inductor's C++ and Triton; none can contract them into one FMA), whereas Triton's
        float32 division is approximate (``div.full``), so a compiled frame could put a
        point on a cell's edge into the neighbouring cell and change its pillar (the
        compiled decoration stage did before this change: docs/benchmarks.md)."""
        return (uv - constant_like(self.origin, uv)) * constant_like(self.cells_per_unit, uv)

    def downsample(self, factor: int) -> Grid:
        """The grid of a feature map ``factor`` times coarser (same extent)."""
        h, w = self.shape
        if h % factor or w % factor:
            raise ValueError(f"grid {h} x {w} is not divisible by {factor}")
        return Grid(self.origin, (self.cell[0] * factor, self.cell[1] * factor), (h // factor, w // factor))

    def cell_centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``[H * W, 2]`` (u, v) of every cell centre, row-major (index = r * W + c)."""
        h, w = self.shape
        cols = (torch.arange(w, device=device, dtype=torch.float64) + 0.5) * self.cell[0] + self.origin[0]
        rows = (torch.arange(h, device=device, dtype=torch.float64) + 0.5) * self.cell[1] + self.origin[1]
        v, u = torch.meshgrid(rows, cols, indexing="ij")
        return torch.stack([u.reshape(-1), v.reshape(-1)], dim=1).to(dtype)


@dataclass
class Projection:
    """Points projected into one view.

    Attributes:
        coords: ``[N, 2]`` float32 continuous cell coordinates (column, row).
        cell: ``[N]`` int64 ``row * W + col`` of the point's cell, -1 outside the grid.
        sample_coords: ``[N, 2]`` where the pillar -> point gather samples the view CNN's
            output, when it differs from ``coords`` (the XZ view keeps each point's samples
            inside its own half of the canvas); ``None``: ``coords``.
    """

    coords: torch.Tensor
    cell: torch.Tensor
    sample_coords: torch.Tensor | None = None

    @property
    def gather_coords(self) -> torch.Tensor:
        """``[N, 2]`` cell coordinates at which the gather samples the view's features."""
        return self.coords if self.sample_coords is None else self.sample_coords

    @property
    def valid(self) -> torch.Tensor:
        return self.cell >= 0

    def pillar_index(self, point_batch: torch.Tensor, grid: Grid) -> torch.Tensor:
        """``[N]`` index of the point's pillar in a flat ``[B * H * W]`` canvas, -1 outside."""
        return torch.where(self.cell >= 0, point_batch * grid.num_cells + self.cell, -1)


class View(ABC):
    """Base class: maps points to a grid over view coordinates (u, v)."""

    name: str = ""
    grid: Grid
    # (low, high) metres of z the view's cells cover, None for any z; the model keeps the
    # points inside the union of its views' ranges.
    z_range: tuple[float, float] | None = None
    # Independent sub-canvases stacked along the rows of the grid (each grid.shape[0] /
    # sections rows high); the view CNN runs on each separately (see ViewNet).
    sections: int = 1

    @abstractmethod
    def view_coordinates(self, xyz: torch.Tensor) -> torch.Tensor:
        """``[N, 2]`` (u, v) of points ``xyz [N, 3]`` in the view's units."""

    @abstractmethod
    def center_offsets(self, xyz: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """``[N, 2]`` offset of each point from its cell centre, in metres."""

    def project(self, xyz: torch.Tensor) -> Projection:
        """Cell coordinates and cell index of points ``xyz [N, 3]`` (float32 metres)."""
        coords = self.grid.cell_coordinates(self.view_coordinates(xyz.float()))
        # Column and row of every point in one pass each (the same integers as one axis at a
        # time, in 6 kernels fewer: inside a CUDA graph each costs a few microseconds).
        cells = coords.floor().long()  # [N, 2] (col, row)
        h, w = self.grid.shape
        inside = ((cells >= 0) & (cells < device_constant((w, h), torch.int64, cells.device))).all(dim=1)
        index = torch.where(inside, cells[:, 1] * w + cells[:, 0], -1)
        return Projection(coords=coords, cell=index)

    def cell_center_coords(self, coords: torch.Tensor) -> torch.Tensor:
        """Continuous coordinates of the centre of each point's cell (cell units)."""
        return coords.floor() + 0.5


class BevView(View):
    """Bird's-eye view: columns along x, rows along y (metres).

    As a view of the model its pillars hold the points within ``grid.z_range``; as the
    backbone's canvas (``limit_z=False``) every point over the grid's x, y extent.
    """

    name = "bev"

    def __init__(self, grid: BevGridConfig, limit_z: bool = True):
        h, w = grid.shape
        x0, x1 = grid.x_range
        y0, y1 = grid.y_range
        self.grid = Grid(origin=(x0, y0), cell=((x1 - x0) / w, (y1 - y0) / h), shape=(h, w))
        self.z_range = grid.z_range if limit_z else None

    def view_coordinates(self, xyz):
        return xyz[:, :2]

    def project(self, xyz: torch.Tensor, unlimited: Projection | None = None) -> Projection:
        """As :meth:`View.project`; ``unlimited``: the same points' projection onto this grid
        without the z limit (the backbone canvas's, which the model has made already),
        reused instead of projecting again."""
        projection = unlimited if unlimited is not None else super().project(xyz)
        if self.z_range is None:
            return projection
        z = xyz[:, 2]
        inside = (z >= self.z_range[0]) & (z < self.z_range[1])
        return Projection(coords=projection.coords, cell=torch.where(inside, projection.cell, -1))

    def center_offsets(self, xyz, coords):
        cell = constant_like(self.grid.cell, xyz)
        return (coords - self.cell_center_coords(coords)) * cell


def _azimuth(xyz: torch.Tensor) -> torch.Tensor:
    """``[N]`` atan2(y, x) in [-pi, pi)."""
    azimuth = torch.atan2(xyz[:, 1], xyz[:, 0])
    return torch.where(azimuth >= math.pi, azimuth - 2 * math.pi, azimuth)


class CylindricalView(View):
    """Cylindrical view (paper §3.2): columns along azimuth atan2(y, x) in [-pi, pi), rows
    along z. Unlike the spherical view it keeps objects' vertical extent undistorted."""

    name = "cyv"

    def __init__(self, grid: CylindricalGridConfig):
        z0, z1 = grid.z_range
        self.grid = Grid(
            origin=(-math.pi, z0),
            cell=(2 * math.pi / grid.azimuth_bins, (z1 - z0) / grid.z_bins),
            shape=(grid.z_bins, grid.azimuth_bins),
        )
        self.z_range = grid.z_range

    def view_coordinates(self, xyz):
        # atan2 returns pi for points on the -x axis; the grid is [-pi, pi).
        return torch.stack([_azimuth(xyz), xyz[:, 2]], dim=1)

    def center_offsets(self, xyz, coords):
        # Azimuth offset as arc length at the point's range, so both offsets are metres.
        rho = torch.linalg.vector_norm(xyz[:, :2], dim=1)
        d = (coords - self.cell_center_coords(coords)) * constant_like(self.grid.cell, xyz)
        return torch.stack([d[:, 0] * rho, d[:, 1]], dim=1)


class SphericalView(View):
    """Spherical view (MVF; paper Eq. 4 and Table 4): columns along azimuth atan2(y, x) in
    [-pi, pi), rows along the inclination arccos((z - h) / d) from +z, with h the sensor's
    height above the frame origin (``SphericalGridConfig.sensor_height``) and d the
    distance to the sensor. About the sensor, not the origin: each laser beam then falls in
    one row, whatever its range; about the origin (2 m below the synthetic sensors), a beam
    would drift across rows with range (a level beam appears 11 degrees high at 10 m)."""

    name = "spv"

    def __init__(self, grid: SphericalGridConfig):
        lo, hi = (math.radians(a) for a in grid.inclination_range_deg)
        self.sensor_height = grid.sensor_height
        self.grid = Grid(
            origin=(-math.pi, lo),
            cell=(2 * math.pi / grid.azimuth_bins, (hi - lo) / grid.inclination_bins),
            shape=(grid.inclination_bins, grid.azimuth_bins),
        )

    def _about_sensor(self, xyz):
        rel = xyz - constant_like([0.0, 0.0, self.sensor_height], xyz)
        distance = torch.linalg.vector_norm(rel, dim=1)
        return rel, distance

    def view_coordinates(self, xyz):
        rel, distance = self._about_sensor(xyz)
        # A point at the sensor itself has no direction: looking straight up (row 0 side)
        # keeps it finite; it lies outside any realistic inclination range.
        cos_inclination = (rel[:, 2] / distance.clamp(min=1e-6)).clamp(-1.0, 1.0)
        inclination = torch.where(distance > 0, torch.acos(cos_inclination), torch.zeros_like(distance))
        return torch.stack([_azimuth(xyz), inclination], dim=1)

    def center_offsets(self, xyz, coords):
        # Angles times the lever arm, so both offsets are metres: azimuth at the horizontal
        # range, inclination at the distance to the sensor.
        rel, distance = self._about_sensor(xyz)
        rho = torch.linalg.vector_norm(rel[:, :2], dim=1)
        d = (coords - self.cell_center_coords(coords)) * constant_like(self.grid.cell, xyz)
        return torch.stack([d[:, 0] * rho, d[:, 1] * distance], dim=1)


class XzView(View):
    """XZ view (paper §5.4 and Table 4): columns along x, rows along z, with separate pillars
    for y < 0 and y >= 0 so that the two sides of the road do not occlude each other.

    The two halves are stacked along the rows of one canvas (``z_bins`` rows for y < 0, then
    ``z_bins`` for y >= 0; ``sections = 2``): the view CNN runs on each half separately
    with shared weights, and a point's gather samples only its own half (its row coordinate
    is kept off the seam), so nothing leaks from one side of the vehicle to the other."""

    name = "xz"
    sections = 2

    def __init__(self, grid: XzGridConfig, x_range: tuple[float, float]):
        x0, x1 = x_range
        z0, z1 = grid.z_range
        self.z_bins = grid.z_bins
        self.z_span = z1 - z0
        self.grid = Grid(
            origin=(x0, z0),
            cell=((x1 - x0) / grid.x_bins, self.z_span / grid.z_bins),
            shape=(2 * grid.z_bins, grid.x_bins),
        )
        self.z_range = grid.z_range

    def _side(self, xyz):
        return (xyz[:, 1] >= 0).to(xyz.dtype)

    def view_coordinates(self, xyz):
        # The y >= 0 half starts one z range above the y < 0 half.
        return torch.stack([xyz[:, 0], xyz[:, 2] + self._side(xyz) * self.z_span], dim=1)

    def project(self, xyz):
        projection = super().project(xyz)
        side = self._side(xyz.float())
        z = float(self.z_bins)
        # Off the seam by half a cell: a sample at a cell centre of the half's edge row takes
        # nothing from the other half's first row (weight 0). Outer edges are left as in every
        # view (neighbours outside the grid contribute zero).
        row = projection.coords[:, 1]
        row = torch.where(side > 0, row.clamp(min=z + 0.5), row.clamp(max=z - 0.5))
        projection.sample_coords = torch.stack([projection.coords[:, 0], row], dim=1)
        # A point whose z lies outside the range could land in the other half's rows.
        z_cell = projection.coords[:, 1] - side * z
        outside = (z_cell < 0) | (z_cell >= z)
        projection.cell = torch.where(outside, -1, projection.cell)
        return projection

    def center_offsets(self, xyz, coords):
        cell = constant_like(self.grid.cell, xyz)
        return (coords - self.cell_center_coords(coords)) * cell


def build_view(name: str, config: ModelConfig) -> View:
    """The view ``name`` ("bev", "cyv", "spv", "xz") with its grid from ``config``."""
    makers = {
        "bev": lambda: BevView(config.grid),
        "cyv": lambda: CylindricalView(config.cylindrical),
        "spv": lambda: SphericalView(config.spherical),
        "xz": lambda: XzView(config.xz, config.grid.x_range),
    }
    if name not in makers:
        raise ValueError(f"unknown view {name!r} (known: {', '.join(makers)})")
    return makers[name]()


def build_views(config: ModelConfig) -> list[View]:
    """The views named in ``config.views``, in order."""
    return [build_view(name, config) for name in config.views]
