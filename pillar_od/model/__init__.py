"""The PillarOD network: views, decoration, PointNet, view CNNs, backbone, heads."""

from .detector import PillarOD, PointRange, output_grid
from .views import BevView, CylindricalView, Grid, Projection, SphericalView, View, XzView, build_views

__all__ = [
    "BevView",
    "CylindricalView",
    "Grid",
    "PillarOD",
    "PointRange",
    "Projection",
    "SphericalView",
    "View",
    "XzView",
    "build_views",
    "output_grid",
]
