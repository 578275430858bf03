"""Runs a trained detector on a point-cloud file and writes the boxes (JSON) and a BEV picture.

    python tools/detect.py runs/synthetic_tiny/last.pt cloud.npy             # [N, 3 + F] array
    python tools/detect.py CKPT sweep.bin --bin-columns 4 --point-features intensity --intensity-scale 255
    python tools/detect.py CKPT nuscenes.bin --bin-columns 5 --point-features intensity ring \\
        --intensity-scale 255 --origin-height 1.8
    python tools/detect.py CKPT cloud.pcd --out detections/ --score-threshold 0.3
    python tools/detect.py CKPT cloud.npy --device cuda --capacity 200000 --cuda-graph

Points are read by the custom dataset's reader (``pillar_od.data.custom.read_point_cloud``:
``.bin``, ``.npy``, ``.npz``, ``.pcd``, with every check the dataset makes) and converted as
the dataset converts them. What the file holds is stated, never guessed; each option
defaults to the checkpoint's training data where that says it:

- ``--bin-columns``: float32 values per row of a ``.bin`` file (the training data's, e.g. 4
  for a KITTI model; otherwise required). A size that is not a whole number of rows is refused.
- ``--point-features``: names of the columns after x, y, z (PCD: field names). Default: the
  training data's features, which the file must then have exactly. Features are mapped to the
  model's inputs by name: one the model takes but the file lacks is zero, one the file has
  but the model does not take is dropped (both warned).
- ``--intensity-scale``: the file's full-scale intensity (255 for 8-bit sensors), divided out.
- ``--origin-height``: the file frame's origin height above the ground (a roof LiDAR's: about
  1.7 to 1.9 m), added to z for the model and subtracted from the boxes again.

Writes ``<stem>.json`` (``{"boxes": [[x, y, z, l, w, h, heading], ...], "scores": [...],
"labels": [...], "label_names": [...]}``, boxes in the point file's frame) and
``<stem>_bev.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from pillar_od.checkpoint import CheckpointError
from pillar_od.data.custom import read_point_cloud
from pillar_od.data.custom.point_files import POINT_SUFFIXES
from pillar_od.data.frame import TYPE_NAMES
from pillar_od.inference import POINT_CHUNK, Detector
from pillar_od.task import Detections
from pillar_od.visualize import render_bev


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", help="a checkpoint written by tools/train.py")
    parser.add_argument("points", help=f"one point file: {', '.join(POINT_SUFFIXES)}")
    parser.add_argument("--out", default=".", help="output folder (default: the current one)")
    parser.add_argument("--device", help="cpu or cuda (default: CUDA when available)")
    parser.add_argument("--bin-columns", type=int, help="float32 values per row of a .bin file")
    parser.add_argument("--point-features", nargs="*", help="names of the columns after x, y, z (PCD fields)")
    parser.add_argument("--intensity-scale", type=float, help="the file's full-scale intensity (e.g. 255)")
    parser.add_argument("--origin-height", type=float, help="metres from the ground up to the file frame's origin")
    parser.add_argument("--drop-nan-points", action="store_true", help="drop NaN / infinite rows instead of failing")
    parser.add_argument(
        "--key", default="points", help="array name in a .npz file (default: points, or its only array)"
    )
    parser.add_argument(
        "--point-chunk",
        type=int,
        default=POINT_CHUNK,
        help=f"run the network's point-wise stages on at most this many points at a time (bounds memory on "
        f"large clouds, same boxes; default {POINT_CHUNK:,}; 0: all at once)",
    )
    parser.add_argument(
        "--capacity",
        type=int,
        help="run the static-shape frame path with buffers of this many points (no host synchronisation "
        "inside the frame; a larger cloud runs the default path, warned)",
    )
    parser.add_argument(
        "--cuda-graph",
        action="store_true",
        help="replay the static-shape frame path as a CUDA graph (needs --capacity and a CUDA device)",
    )
    parser.add_argument(
        "--fold-batch-norm",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="fold each convolution's BatchNorm into it, and on CUDA its ReLU into one cuDNN call (the "
        "default; the same boxes to float rounding); --no-fold-batch-norm runs the layers as trained",
    )
    parser.add_argument(
        "--score-threshold", type=float, default=0.3, help="boxes drawn and written above this score (default 0.3)"
    )
    return parser.parse_args(argv)


def check_device(device: str | None) -> str | None:
    """``device`` if this torch can use it; ValueError saying why not (e.g. a CPU build)."""
    if device is None:
        return None
    try:
        parsed = torch.device(device)
    except RuntimeError:
        raise ValueError(f"--device must be cpu or cuda (or cuda:N), got {device!r}") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch is a CPU build" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ValueError(f"--device {device}: CUDA is not available ({build}); use --device cpu")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: there are {torch.cuda.device_count()} CUDA device(s)")
    elif parsed.type != "cpu":
        raise ValueError(f"--device must be cpu or cuda (or cuda:N), got {device!r}")
    return device


def read_cloud(path: Path, detector: Detector, args: argparse.Namespace) -> tuple[torch.Tensor, float]:
    """The file's points as the model takes them (in its range, its features by name, in its
    convention: :meth:`Detector.prepare_points`), and the origin height that was added to z."""
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give one point file ({', '.join(POINT_SUFFIXES)})")
    if not path.exists():
        raise ValueError(f"point file {path} does not exist")
    trained_on = detector.config.data.source  # how the training data's files were read
    model_features = tuple(trained_on.point_features)
    names = tuple(args.point_features) if args.point_features is not None else model_features
    bin_columns = args.bin_columns if args.bin_columns is not None else trained_on.bin_columns
    if path.suffix.lower() == ".bin" and bin_columns is None:
        raise ValueError(
            f"{path}: a .bin file does not say how many float32 values a row has and the checkpoint's "
            f"{detector.config.data.dataset} data has no .bin files: give --bin-columns (and --point-features)"
        )
    scale = args.intensity_scale if args.intensity_scale is not None else trained_on.intensity_scale
    origin = args.origin_height if args.origin_height is not None else trained_on.origin_height
    points, _ = read_point_cloud(
        path,
        names,
        bin_columns=bin_columns,
        intensity_scale=scale,
        origin_height=origin,
        drop_nan_points=args.drop_nan_points,
        npz_key=args.key,
        exact_columns=args.point_features is None,
    )
    return detector.prepare_points(points, names, source=str(path)), origin


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        device = check_device(args.device)
        if args.point_chunk < 0:
            raise ValueError(f"--point-chunk must be >= 0 (0: no chunks), got {args.point_chunk}")
        detector = Detector.from_checkpoint(
            args.checkpoint,
            device=device,
            point_chunk=args.point_chunk or None,
            capacity=args.capacity,
            cuda_graph=args.cuda_graph,
            fold_batch_norm=args.fold_batch_norm,
        )
        points, origin_height = read_cloud(Path(args.points), detector, args)
    except (CheckpointError, ValueError) as exc:  # DataError is a ValueError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    grid = detector.config.model.grid
    result = detector.detect_batch([points])[0].to("cpu") if len(points) else Detections.empty()
    boxes, scores, labels = result.boxes.numpy(), result.scores.numpy(), result.labels.numpy()
    keep = scores >= args.score_threshold
    boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
    file_boxes = boxes.copy()
    file_boxes[:, 2] -= origin_height  # back to the point file's frame

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.points).stem
    record = {
        "points_file": str(args.points),
        "checkpoint": str(args.checkpoint),
        "boxes": file_boxes.round(4).tolist(),
        "scores": scores.round(4).tolist(),
        "labels": labels.tolist(),
        "label_names": [TYPE_NAMES[int(t)] for t in labels],
    }
    json_path = out / f"{stem}.json"
    json_path.write_text(json.dumps(record, indent=1) + "\n")
    picture = out / f"{stem}_bev.png"
    render_bev(
        points,
        pred_boxes=boxes,
        x_range=grid.x_range,
        y_range=grid.y_range,
        pixels_per_metre=max(4.0, 1024 / (grid.x_range[1] - grid.x_range[0])),
        path=picture,
    )
    print(f"{len(scores)} boxes with score >= {args.score_threshold}; wrote {json_path} and {picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
