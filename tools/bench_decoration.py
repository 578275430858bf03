"""Times point decoration: the fused pillar_statistics op against the torch chain it
replaced, in the same run, and against the memory floor.

    python tools/bench_decoration.py                   # CPU (--threads 1 on a shared machine)
    python tools/bench_decoration.py --device cuda     # GPU
    python tools/bench_decoration.py --device cuda --json decoration.json

The frame is Waymo-scale: 154,000 points (dense near the sensor, as a LiDAR's), the paper's
BEV grid (512 x 512 over 150.4 m) and cylindrical grid (2560 azimuth x 100 z bins), batch 1.
Rows:

- ``decoration compact``: the model's decoration stage after projection (the projections
  are inputs, as in ``PillarOD.forward``), ours (``PointDecoration``, one fused op per
  view) against the chain of index_add_ / gather / stack ops it replaced;
- ``decoration release``: the release's 46 features through the fused op, and the same
  features with the op's pure-torch reference;
- ``pillar_statistics <view>``: the op alone, against its reference;
- ``decoration stage (graph)`` (CUDA; ``(static)`` on the CPU): the model's whole decoration
  stage as the static-shape frame runs it (range mask, every view's projection, the
  decoration), replayed as one CUDA graph, against the same stage of the eager frame
  (the crop to the range, a host synchronisation, then projection and decoration). This is
  the stage that issue 14's 0.3 ms target is about; inside the full frame's graph the
  stages cannot be timed apart.
- ``decoration stage (cgraph)`` (CUDA, or ``--compile-stage`` on the CPU): the same stage
  compiled (``torch.compile(fullgraph=True)``, static shapes) and then captured, as
  ``Detector(compile_frame=True, cuda_graph=True)`` runs it inside its frame: the
  element-wise chains of the range mask, projections and decoration fuse into a few kernels.

The floor is each input read once and each output written once, over the measured
device-to-device copy bandwidth (CUDA only). Times are medians after warm-up (CUDA events
on the GPU), rotating among several frames so that repeats do not measure the cache.
"""

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

import pillar_ext
from pillar_ext.reference import pillar_statistics_reference
from pillar_od.config import ModelConfig, load_config
from pillar_od.inference import capture_cuda_graph
from pillar_od.model import PillarOD
from pillar_od.model import decoration as decoration_module
from pillar_od.model.decoration import PointDecoration
from pillar_od.model.views import build_views
from pillar_od.profiling import copy_bandwidth_gbps, device_description, median_ms, print_bench_header
from pillar_od.profiling import format_optional as fmt

NUM_POINTS = 154_000
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def torch_chain(points, point_batch, batch_size, views, projections):
    """The compact decoration as the model computed it before the fused op (all features)."""
    points = points.float()
    xyz = points[:, :3]
    features = [points]
    for view, projection in zip(views, projections):
        valid = projection.valid
        features.append(view.center_offsets(xyz, projection.coords) * valid[:, None])
        pillar = projection.pillar_index(point_batch, view.grid)
        num_pillars = batch_size * view.grid.num_cells
        index = pillar.clamp(min=0)
        weight = valid.to(xyz.dtype)
        count = xyz.new_zeros(num_pillars).index_add_(0, index, weight)
        point_count = count[index].clamp(min=1.0)
        total = xyz.new_zeros(num_pillars, 3).index_add_(0, index, xyz * weight[:, None])
        mean = total[index] / point_count[:, None]
        offset = (xyz - mean) * weight[:, None]
        features.append(offset)
        features.append((torch.log1p(point_count) * weight)[:, None])
        products = torch.stack([offset[:, i] * offset[:, j] for i, j in _PAIRS], dim=1)
        cov = xyz.new_zeros(num_pillars, 6).index_add_(0, index, products)
        features.append(cov[index] / point_count[:, None] * weight[:, None])
    return torch.cat(features, dim=1)


def lidar_frame(num_points: int, seed: int) -> torch.Tensor:
    """``[N, 5]`` points of a LiDAR-like frame: range 2-75 m, denser near the sensor;
    heights around the road with some taller structure; intensity and elongation."""
    g = torch.Generator().manual_seed(seed)
    r = 2 + 73 * torch.rand(num_points, generator=g) ** 2
    a = (torch.rand(num_points, generator=g) * 2 - 1) * math.pi
    z = torch.where(
        torch.rand(num_points, generator=g) < 0.6,
        -0.2 + 0.05 * torch.randn(num_points, generator=g),
        torch.rand(num_points, generator=g) * 4 - 0.5,
    )
    return torch.stack(
        [r * a.cos(), r * a.sin(), z, torch.rand(num_points, generator=g), torch.rand(num_points, generator=g)], dim=1
    )


@dataclass
class Row:
    case: str
    ours_ms: float
    peer_ms: float | None
    peer: str
    speedup: float | None
    floor_ms: float | None
    bytes_moved: int


def model_config(layout: str) -> ModelConfig:
    return load_config(None, [f"model.decoration.layout={layout}"]).model


class ReferenceStatistics:
    """Runs PointDecoration with the op's pure-torch reference (the fallback path)."""

    def __enter__(self):
        self._saved = decoration_module.pillar_ext.pillar_statistics

        def reference(coords, pillar, num_pillars, *, log_count=True, check_index=True):
            return pillar_statistics_reference(coords, pillar, num_pillars, log_count)

        decoration_module.pillar_ext.pillar_statistics = reference
        return self

    def __exit__(self, *exc):
        decoration_module.pillar_ext.pillar_statistics = self._saved


def run(
    device, num_points: int, sets: int, warmup: int, reps: int, compile_stage: bool = False
) -> tuple[list[Row], float | None]:
    bandwidth = copy_bandwidth_gbps(device)
    compact, release = model_config("compact"), model_config("release")
    views = build_views(compact)
    frames = []
    for k in range(sets):
        points = lidar_frame(num_points, seed=k).to(device)
        batch = torch.zeros(num_points, dtype=torch.int64, device=device)
        projections = [v.project(points[:, :3]) for v in views]
        frames.append((points, batch, projections, {v.name: p for v, p in zip(views, projections)}))
    n = num_points
    ours_compact, ours_release = PointDecoration(compact), PointDecoration(release)
    # Floor of the stage: points [N, 5], batch [N] int64, per view coords [N, 2] and cell [N]
    # int64 read; features written.
    stage_in = n * (5 * 4 + 8) + len(views) * n * (2 * 4 + 8)
    rows = []

    def add(case, ours, peer, peer_name, bytes_moved):
        ours_ms = median_ms(ours, device, sets, warmup, reps)
        peer_ms = median_ms(peer, device, sets, warmup, reps) if peer else None
        floor = bytes_moved / (bandwidth * 1e9) * 1e3 if bandwidth else None
        rows.append(Row(case, ours_ms, peer_ms, peer_name, peer_ms / ours_ms if peer_ms else None, floor, bytes_moved))

    # Same features, checked once before timing.
    p, b, proj, by_name = frames[0]
    torch.testing.assert_close(ours_compact(p, b, 1, by_name), torch_chain(p, b, 1, views, proj), rtol=1e-5, atol=1e-5)

    add(
        "decoration compact (29)",
        lambda k: ours_compact(frames[k][0], frames[k][1], 1, frames[k][3]),
        lambda k: torch_chain(frames[k][0], frames[k][1], 1, views, frames[k][2]),
        "torch chain before the op",
        stage_in + n * ours_compact.width * 4,
    )

    def release_reference(k):
        with ReferenceStatistics():
            return ours_release(frames[k][0], frames[k][1], 1, frames[k][3])

    add(
        "decoration release (46)",
        lambda k: ours_release(frames[k][0], frames[k][1], 1, frames[k][3]),
        release_reference,
        "same, op's torch reference",
        stage_in + n * ours_release.width * 4,
    )

    for i, view in enumerate(views):
        pillars = [f[2][i].pillar_index(f[1], view.grid) for f in frames]
        xyz = [f[0][:, :3].contiguous() for f in frames]
        cells = view.grid.num_cells
        add(
            f"pillar_statistics {view.name}",
            lambda k, xyz=xyz, pillars=pillars, cells=cells: pillar_ext.pillar_statistics(
                xyz[k], pillars[k], cells, check_index=False
            ),
            lambda k, xyz=xyz, pillars=pillars, cells=cells: pillar_statistics_reference(
                xyz[k], pillars[k], cells, True
            ),
            "reference (torch index_add_)",
            n * (3 * 4 + 8 + 13 * 4),
        )
    rows += stage_rows(
        device, compact, frames, sets, warmup, reps, bandwidth, stage_in + n * ours_compact.width * 4, compile_stage
    )
    return rows, bandwidth


def stage_rows(
    device, config: ModelConfig, frames, sets, warmup, reps, bandwidth, bytes_moved, compile_stage: bool
) -> list[Row]:
    """The decoration stage of the static frame (a CUDA graph on the GPU), and compiled
    first when ``compile_stage``, against the eager frame's (see the module docstring); all
    are PillarOD's own code."""
    model = PillarOD(config).to(device).eval()

    def eager(points, batch):
        return model.decoration_stage(points, batch, 1).decorated

    def static(points, batch):
        stage = model.decoration_stage(points, batch, 1, torch.ones_like(batch, dtype=torch.bool))
        return stage.decorated, stage.keep

    points, batch = frames[0][0], frames[0][1]
    features, keep = static(points, batch)  # also creates the per-device constants before any capture
    want = eager(points, batch)
    # CUDA sums the pillar statistics with atomics, in a different order on every run: the
    # first H200 run of this check differed by 1.5e-5 on 3 of 4.5M features.
    torch.testing.assert_close(features[keep], want, rtol=1e-4, atol=1e-4)
    peer_ms = median_ms(lambda k: eager(frames[k][0], frames[k][1]), device, sets, warmup, reps)
    floor = bytes_moved / (bandwidth * 1e9) * 1e3 if bandwidth else None
    variants = [("graph" if device.type == "cuda" else "static", static)]
    if compile_stage:
        compiled = torch.compile(static, fullgraph=True, dynamic=False)
        features, keep = compiled(points, batch)
        # Fused kernels round differently (the decoration's divisions and means).
        torch.testing.assert_close(features[keep], want, rtol=1e-4, atol=1e-4)
        variants.append(("cgraph" if device.type == "cuda" else "compiled", compiled))
    rows = []
    for label, stage in variants:
        if device.type == "cuda":
            buffer, batch_buffer = points.clone(), batch.clone()
            graph, _ = capture_cuda_graph(lambda s=stage, p=buffer, b=batch_buffer: s(p, b), device)

            def ours(k, graph=graph, buffer=buffer):
                buffer.copy_(frames[k][0])
                graph.replay()

        else:

            def ours(k, stage=stage):
                return stage(frames[k][0], frames[k][1])

        ours_ms = median_ms(ours, device, sets, warmup, reps)
        rows.append(
            Row(
                f"decoration stage ({label})",
                ours_ms,
                peer_ms,
                "eager stage (crop + sync)",
                peer_ms / ours_ms,
                floor,
                bytes_moved,
            )
        )
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--points", type=int, default=NUM_POINTS)
    parser.add_argument("--sets", type=int, default=3, help="frames rotated between runs")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--reps", type=int, default=None, help="timed runs (default 50 CUDA, 10 CPU)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    parser.add_argument(
        "--compile-stage",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also time the decoration stage compiled (default: on CUDA only; compiling takes a minute on a CPU)",
    )
    args = parser.parse_args(argv)
    compile_stage = args.compile_stage if args.compile_stage is not None else args.device.startswith("cuda")
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    reps = args.reps if args.reps is not None else (50 if device.type == "cuda" else 10)
    with torch.no_grad():
        rows, bandwidth = run(device, args.points, args.sets, args.warmup, reps, compile_stage)
    head = f"{'case':<26} {'ours ms':>9} {'peer ms':>9} {'x':>6} {'floor ms':>9} {'/floor':>7}  peer"
    frame = f"frame: {args.points:,} points, BEV 512 x 512 + cylindrical 2560 x 100, batch 1"
    print_bench_header(device, bandwidth, head, setup=frame)
    for r in rows:
        ratio = r.ours_ms / r.floor_ms if r.floor_ms else None
        print(
            f"{r.case:<26} {r.ours_ms:>9.3f} {fmt(r.peer_ms, '9.3f'):>9} {fmt(r.speedup, '6.2f'):>6} "
            f"{fmt(r.floor_ms, '9.4f'):>9} {fmt(ratio, '7.1f'):>7}  {r.peer}"
        )
    result = {
        "device": device_description(device),
        "torch": torch.__version__,
        "points": args.points,
        "copy_gbps": bandwidth,
        "rows": [asdict(r) for r in rows],
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
