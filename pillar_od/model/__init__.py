"""The PillarOD network: views, decoration, PointNet, view CNNs, backbone, heads."""

from .detector import DetectorOutput, PillarOD
from .views import BevView, CylindricalView, Grid, Projection, View, build_views

__all__ = ["BevView", "CylindricalView", "DetectorOutput", "Grid", "PillarOD", "Projection", "View", "build_views"]
