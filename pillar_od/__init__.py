"""pillar-od: Pillar-based Object Detection for Autonomous Driving (Wang et al., ECCV 2020)."""

__version__ = "0.1.0"
