"""The model, training step and inference on a GPU (skipped without one)."""

from __future__ import annotations

import math

import pytest
import torch

import pillar_od
from pillar_od.config import CONFIG_DIR
from pillar_od.model import PillarOD

from ..tools import FAST_RUN, load_tool
from .conftest import tiny_config
from .scenes import batch_for, make_frame

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


@pytest.mark.cuda
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_presets_on_cuda_match_the_cpu(preset, dtype):
    cfg = tiny_config(preset)
    torch.manual_seed(0)
    model = PillarOD(cfg.model).eval()
    batch = batch_for(cfg.model, [make_frame(0), make_frame(1)])
    with torch.no_grad():
        expected = model(batch.points, batch.point_batch, 2)
        gpu = model.cuda().to(memory_format=torch.channels_last)
        cuda_batch = batch.to("cuda")
        with torch.autocast("cuda", dtype=dtype, enabled=dtype != torch.float32):
            got = gpu(cuda_batch.points, cuda_batch.point_batch, 2)
    tolerance = 1e-3 if dtype == torch.float32 else 0.1
    torch.testing.assert_close(got.cls_logits.float().cpu(), expected.cls_logits, atol=tolerance, rtol=tolerance)
    torch.testing.assert_close(
        got.box_regression.float().cpu(), expected.box_regression, atol=tolerance, rtol=tolerance
    )


@pytest.mark.cuda
def test_training_and_detection_on_cuda(tmp_path):
    train = load_tool("train")
    settings = [
        a
        for s in FAST_RUN + ["train.steps=3", "data.num_workers=0", "decode.score_threshold=0.0"]
        for a in ("--set", s)
    ]
    assert train.main(["--device", "cuda", "--out", str(tmp_path / "run"), *settings]) == 0
    detector = pillar_od.Detector.from_checkpoint(tmp_path / "run" / "last.pt", device="cuda")
    points = make_frame(0).points.cuda()
    boxes, scores, labels = detector.detect(points)
    assert boxes.device.type == "cuda" and boxes.shape[1] == 7 and len(scores) == len(labels) > 0


def _points_near_cell_edges(view, generator: torch.Generator) -> torch.Tensor:
    """``[N, 3]`` float32 points of ``view``'s range: a random cloud, and for the linear
    views (BEV, XZ) points on every column edge and within two float32 steps of it."""
    n = 1_000_000
    xyz = torch.rand(n, 3, generator=generator) * torch.tensor([150.0, 150.0, 8.0]) - torch.tensor([75.0, 75.0, 3.0])
    if view.name not in ("bev", "xz"):
        return xyz
    w = view.grid.shape[1]
    edges = (torch.arange(w + 1, dtype=torch.float64) * view.grid.cell[0] + view.grid.origin[0]).float()
    near = [edges]
    for direction in (-1.0, 1.0):
        step = edges
        for _ in range(2):
            step = torch.nextafter(step, torch.full_like(step, direction * math.inf))
            near.append(step)
    x = torch.cat(near)
    others = xyz[: x.numel(), 1:]
    return torch.cat([xyz, torch.cat([x[:, None], others], dim=1)])


@pytest.mark.cuda
@pytest.mark.parametrize("name", ["bev", "cyv", "spv", "xz"])
def test_a_compiled_projection_puts_every_point_in_the_eager_cell(name):
    """The compiled frame (torch.compile, Triton kernels) projects the points as the eager
    one does: a point in another cell would change its pillar's statistics.

    The linear views (BEV, XZ) bit for bit, points on and beside every column edge
    included: ``Grid.cell_coordinates`` is a subtraction and a product, which round alike
    in every kernel (Triton's float32 quotient is approximate, ``div.full``). The angular
    views' atan2 and acos come from Triton's libdevice, within a few float32 steps of
    CUDA's: their coordinates agree to that, and a point may change cells only when its
    eager coordinate is that close to a cell edge."""
    from pillar_od.model.views import build_view

    view = build_view(name, tiny_config().model)
    xyz = _points_near_cell_edges(view, torch.Generator().manual_seed(0)).cuda()
    eager = view.project(xyz)
    compiled = torch.compile(view.project, fullgraph=True, dynamic=False)(xyz)
    moved = compiled.cell != eager.cell
    if name in ("bev", "xz"):
        assert int(moved.sum()) == 0, (
            f"{int(moved.sum())} of {xyz.shape[0]} points in another {name} cell when compiled"
        )
        assert torch.equal(compiled.coords, eager.coords)
        return
    rtol, atol = 2e-6, 1e-4  # cell units: a few float32 steps of a coordinate up to 2560
    torch.testing.assert_close(compiled.coords, eager.coords, rtol=rtol, atol=atol)
    to_edge = (eager.coords - eager.coords.round()).abs()
    near_edge = (to_edge <= atol + rtol * eager.coords.abs()).any(dim=1)
    assert not (moved & ~near_edge).any(), f"{int((moved & ~near_edge).sum())} points away from an edge moved cell"
