"""pillar-od: Pillar-based Object Detection for Autonomous Driving (Wang et al., ECCV 2020).

``pillar_od.Detector`` (see :mod:`pillar_od.inference`) runs a trained checkpoint on point
clouds. It is imported on first use, so that ``import pillar_od.data`` stays light.
"""

__version__ = "0.1.0"

__all__ = ["Detector", "__version__"]


def __getattr__(name):
    if name == "Detector":
        from .inference import Detector

        return Detector
    raise AttributeError(f"module 'pillar_od' has no attribute {name!r}")
